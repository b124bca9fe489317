"""The memory allocator of training and planning processes (models.allocator), measured in
real subprocesses: page faults of a loop that allocates and frees big tensors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from models.allocator import (
    APPLIED_VAR,
    ENV_VAR,
    GLIBC_TUNABLES,
    JEMALLOC_CONF,
    AllocatorError,
    allocator_env,
    find_jemalloc,
)

BASE = {"PATH": os.environ.get("PATH", ""), "HOME": os.environ.get("HOME", "/tmp")}

# Allocates and frees a 64 MB tensor, writing every page, 12 times after two warm-ups, and
# prints the minor page faults of the 12 and what current_allocator() says.
FAULTS = """
import json, resource, torch
from models.allocator import current_allocator
def churn():
    x = torch.empty(16 * 1024 * 1024)
    x.fill_(1.0)
    return float(x[-1])
churn(); churn()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(12):
    churn()
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(json.dumps({"faults": faults, "allocator": current_allocator()}))
"""


def _faults(env: dict[str, str]) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", FAULTS], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_jemalloc_is_installed_and_chosen_by_default():
    # ./run installs libjemalloc2 (Debian); without it auto falls back to glibc's tunables.
    path = find_jemalloc()
    assert path is not None, "libjemalloc.so.2 missing: ./run installs libjemalloc2"
    env = allocator_env(BASE)
    assert env["LD_PRELOAD"] == path
    assert env["MALLOC_CONF"] == JEMALLOC_CONF
    assert env[APPLIED_VAR] == "jemalloc"
    assert "GLIBC_TUNABLES" not in env


def test_existing_settings_are_kept():
    env = allocator_env({**BASE, "LD_PRELOAD": "libfoo.so", "MALLOC_CONF": "narenas:1"})
    assert env["LD_PRELOAD"].split() == [find_jemalloc(), "libfoo.so"]
    assert env["MALLOC_CONF"] == "narenas:1"
    again = allocator_env(env)  # jemalloc already preloaded: not twice
    assert again["LD_PRELOAD"] == env["LD_PRELOAD"]

    tuned = allocator_env(
        {**BASE, ENV_VAR: "glibc", "GLIBC_TUNABLES": "glibc.malloc.mmap_max=5:glibc.rtld.x=1"}
    )
    tunables = tuned["GLIBC_TUNABLES"].split(":")
    assert tunables[:2] == ["glibc.malloc.mmap_max=5", "glibc.rtld.x=1"]
    assert set(tunables[2:]) == {
        t for t in GLIBC_TUNABLES.split(":") if not t.startswith("glibc.malloc.mmap_max=")
    }
    assert "LD_PRELOAD" not in tuned
    assert tuned[APPLIED_VAR] == "glibc"


def test_system_leaves_the_environment_alone_and_bad_choices_are_refused():
    env = allocator_env({**BASE, ENV_VAR: "system", "LD_PRELOAD": "libfoo.so"})
    assert env == {**BASE, ENV_VAR: "system", "LD_PRELOAD": "libfoo.so", APPLIED_VAR: "system"}
    with pytest.raises(AllocatorError, match="auto, jemalloc, glibc, system"):
        allocator_env({**BASE, ENV_VAR: "tcmalloc"})


@pytest.mark.parametrize("choice", ["jemalloc", "glibc"])
def test_freed_memory_is_reused_without_page_faults(choice):
    # 12 x 64 MB written page by page: glibc's default maps and unmaps each one (16,384
    # faults of 4 kB each time); a kept allocator faults it in once, before the loop.
    system = _faults({**BASE, **_pythonpath()})
    chosen = _faults({**allocator_env({**BASE, ENV_VAR: choice}), **_pythonpath()})
    assert system["allocator"] == "system"
    assert chosen["allocator"] == choice
    assert system["faults"] > 12 * 16384 // 2, system
    assert chosen["faults"] * 20 < system["faults"], (chosen, system)


def test_reexec_keeps_the_process_and_its_arguments():
    code = (
        "import os, sys; from models.allocator import current_allocator, reexec_with_allocator;"
        "print(os.getpid(), current_allocator(), sys.argv[1:], flush=True);"
        "reexec_with_allocator()"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, "--an", "argument"],
        env={**BASE, **_pythonpath()},
        capture_output=True,
        text=True,
        check=True,
    )
    first, second = out.stdout.strip().splitlines()  # the second run does not re-execute
    assert first.split()[0] == second.split()[0]  # same PID
    assert first.split()[1] == "system" and second.split()[1] == "jemalloc"
    assert first.split(maxsplit=2)[2] == second.split(maxsplit=2)[2] == "['--an', 'argument']"


def test_cli_training_commands_run_under_the_allocator():
    # A bad choice stops a computing command before it starts, with a readable message,
    # and leaves the others alone.
    bad = {**BASE, **_pythonpath(), ENV_VAR: "bogus"}

    def run(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, *args], env=env, capture_output=True, text=True)

    for command in (
        ("-m", "models", "train-dynamics"),
        ("-m", "backend.cli", "models", "train-reward"),
    ):
        refused = run(*command, "--help", env=bad)
        assert refused.returncode == 1, command
        assert "error: REQUEST3D_ALLOCATOR='bogus' is not one of" in refused.stderr
    ok = run("-m", "backend.cli", "models", "params", "--preset", "tiny", env=bad)
    assert ok.returncode == 0, ok.stderr
    good = run("-m", "models", "train-dynamics", "--help", env={**BASE, **_pythonpath()})
    assert good.returncode == 0 and "--preset" in good.stdout


def _pythonpath() -> dict[str, str]:
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return {"PYTHONPATH": root, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
