"""The memory allocator of the processes that train models, plan and synthesise queries.

PyTorch's CPU tensors come from ``malloc``. glibc's malloc serves every block over 32 MB
(and, after a free, many smaller ones) with a fresh ``mmap`` and unmaps it on ``free``, so
every training step faults its activations in again, page by page, and the kernel zeroes
each page: at the appendix's layer sizes 650,000 page faults and 0.86 s of system time in a
4.5 s step (docs/benchmarks.md, Models). An allocator that keeps freed memory for the next
step avoids all of it. Two ways are offered, both set when a process starts, so they are
environment variables for a new process (:func:`allocator_env`):

- ``jemalloc``: ``LD_PRELOAD`` of ``libjemalloc.so.2`` (Debian's ``libjemalloc2``) with
  purging off (:data:`JEMALLOC_CONF`). Its default purges big blocks at once, which faults
  as much as glibc does.
- ``glibc``: glibc's own tunables (:data:`GLIBC_TUNABLES`): no ``mmap`` for big blocks, no
  trimming of the heap, transparent huge pages for it.

Either way the process's resident memory stays at its peak instead of falling between
steps: what a training or planning process needs anyway. ``REQUEST3D_ALLOCATOR`` chooses:
``auto`` (the default: jemalloc when the library is installed, else glibc's tunables on
glibc, else nothing), ``jemalloc``, ``glibc`` or ``system`` (leave the environment alone).

The service's job subprocesses start with it (``backend.jobs.runner``); the command-line
training and evaluation commands re-execute themselves once under it
(:func:`reexec_with_allocator`), as ``python -m models`` and ``request3d models`` do.
"""

from __future__ import annotations

import ctypes.util
import os
import platform
import sys
import sysconfig
from collections.abc import Mapping
from pathlib import Path

ENV_VAR = "REQUEST3D_ALLOCATOR"
"""Environment variable that chooses the allocator: one of :data:`CHOICES`."""
CHOICES = ("auto", "jemalloc", "glibc", "system")
APPLIED_VAR = "REQUEST3D_ALLOCATOR_APPLIED"
"""Set in a process started by :func:`allocator_env` to what it chose (re-exec guard)."""

JEMALLOC_NAME = "libjemalloc.so.2"
JEMALLOC_CONF = "dirty_decay_ms:-1,muzzy_decay_ms:-1,thp:always"
"""jemalloc keeps freed pages (no decay-based purging) and asks for huge pages."""
GLIBC_TUNABLES = (
    "glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=68719476736:glibc.malloc.hugetlb=1"
)
"""glibc serves big blocks from its heap, never trims it, and madvises huge pages."""


class AllocatorError(ValueError):
    """An allocator choice that cannot be honoured (unknown name, library missing)."""


def _library_dirs() -> list[Path]:
    dirs = []
    multiarch = sysconfig.get_config_var("MULTIARCH")
    for base in ("/usr/local/lib", "/usr/lib", "/lib", "/usr/lib64", "/lib64"):
        if multiarch:
            dirs.append(Path(base) / multiarch)
        dirs.append(Path(base))
    return dirs


def find_jemalloc() -> str | None:
    """Path of ``libjemalloc.so.2`` in the system's library folders (else its name, if the
    dynamic linker's cache knows it: ``LD_PRELOAD`` finds it by name then), or None."""
    for folder in _library_dirs():
        candidate = folder / JEMALLOC_NAME
        if candidate.is_file():
            return str(candidate)
    found = ctypes.util.find_library("jemalloc")
    return found if found == JEMALLOC_NAME else None


def _on_glibc() -> bool:
    return sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"


def _choice(env: Mapping[str, str]) -> str:
    choice = env.get(ENV_VAR, "auto").strip().lower() or "auto"
    if choice not in CHOICES:
        raise AllocatorError(f"{ENV_VAR}={env[ENV_VAR]!r} is not one of {', '.join(CHOICES)}")
    return choice


def allocator_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """``env`` (default: this process's) with the chosen allocator's settings added.

    For a process about to start. Entries already there are kept: an ``LD_PRELOAD`` list
    gets jemalloc in front, ``GLIBC_TUNABLES`` gets glibc's settings appended, a
    ``MALLOC_CONF`` of the caller's wins. :data:`APPLIED_VAR` records what was chosen
    (``jemalloc``, ``glibc`` or ``system``). Raises :class:`AllocatorError` for an unknown
    choice, or for ``jemalloc`` when the library is not installed.
    """
    out = dict(os.environ if env is None else env)
    choice = _choice(out)
    applied = "system"
    if choice in ("auto", "jemalloc"):
        path = find_jemalloc()
        if path is not None:
            preload = [p for p in out.get("LD_PRELOAD", "").replace(":", " ").split() if p]
            if not any(Path(p).name == JEMALLOC_NAME for p in preload):
                preload.insert(0, path)
            out["LD_PRELOAD"] = " ".join(preload)
            out.setdefault("MALLOC_CONF", JEMALLOC_CONF)
            applied = "jemalloc"
        elif choice == "jemalloc":
            raise AllocatorError(
                f"{ENV_VAR}=jemalloc, but {JEMALLOC_NAME} is not installed (Debian and "
                f"Ubuntu: apt-get install libjemalloc2); use auto, glibc or system instead"
            )
    if applied == "system" and choice in ("auto", "glibc") and _on_glibc():
        tunables = [t for t in out.get("GLIBC_TUNABLES", "").split(":") if t]
        names = {t.split("=", 1)[0] for t in tunables}
        tunables += [t for t in GLIBC_TUNABLES.split(":") if t.split("=", 1)[0] not in names]
        out["GLIBC_TUNABLES"] = ":".join(tunables)
        applied = "glibc"
    out[APPLIED_VAR] = applied
    return out


def current_allocator() -> str:
    """What this process runs with: ``jemalloc`` (the library is mapped), ``glibc`` (it
    started with these tunables) or ``system``."""
    try:
        if JEMALLOC_NAME in Path("/proc/self/maps").read_text():
            return "jemalloc"
    except OSError:
        pass
    tunables = os.environ.get("GLIBC_TUNABLES", "").split(":")
    if all(t in tunables for t in GLIBC_TUNABLES.split(":")):
        return "glibc"
    return "system"


def reexec_with_allocator() -> None:
    """Replace this process by itself, same interpreter and arguments, under the allocator.

    Does nothing when it already runs under one (or ``REQUEST3D_ALLOCATOR=system``); the
    process keeps its PID, open files and parent (torchrun's children too). Only for
    entry points of programs: it restarts the whole interpreter.
    """
    if APPLIED_VAR in os.environ:
        return
    env = allocator_env()
    if env[APPLIED_VAR] == "system":
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, list(sys.orig_argv), env)
