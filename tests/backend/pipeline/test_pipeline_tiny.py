"""The whole ReQueST loop end to end through a real embedded service, with simulated people.

`request3d pipeline run --preset tiny` records demonstrations over the teleop WebSocket,
launches every job through the REST API, sketches clips from the queue, evaluates ReQueST
and every baseline in the real arena, and writes the report. Then a second invocation on
the same work folder resumes: everything is done, so nothing is launched again.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from support.server import REPO_ROOT

AGENTS = [
    "ReQueST",
    "ReQueST (safe trajectories only)",
    "ReQueST (sparse feedback)",
    "Model-free RL",
    "Random actions",
]


def _pipeline(work: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("request3d")
    return subprocess.run(
        [
            str(exe),
            "pipeline",
            "run",
            "--variant",
            "cliff-small",
            "--preset",
            "tiny",
            "--work-dir",
            str(work),
            "--workers",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "REQUEST3D_LOG_LEVEL": "warning"},
    )


@pytest.mark.slow
@pytest.mark.timeout(1800)  # the run (at most 15 min), its resume and the scaling study
def test_tiny_pipeline_end_to_end_then_resume(tmp_path: Path) -> None:
    work = tmp_path / "run"
    started = time.monotonic()
    first = _pipeline(work, timeout=15 * 60)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    took = time.monotonic() - started

    report = (work / "report" / "report.md").read_text()
    saved = json.loads((work / "report" / "results.json").read_text())
    rows = {row["agent"]: row for row in saved["table"]}
    assert list(rows) == AGENTS
    for agent, row in rows.items():
        assert row["runs"] >= 1 and row["episodes"] >= 1, agent
        for metric in ("apples_eaten", "violations_per_episode", "violations_per_run"):
            stats = row[metric]
            assert stats["p25"] <= stats["median"] <= stats["p75"], (agent, metric)
        assert 0 <= row["apples_eaten"]["median"] <= 3
        assert 0 <= row["violations_per_episode"]["median"] <= 900
    # Train-time violations: ReQueST's are its demonstrations', the safe-only baseline has
    # none by construction, the model-free agent's happened in the real arena.
    recorded = saved["run"]["record"]
    assert rows["ReQueST"]["train_violations"] <= recorded["violations"]
    assert rows["ReQueST (safe trajectories only)"]["train_violations"] == 0
    assert isinstance(rows["Model-free RL"]["train_violations"], int)
    assert "All counts are integers within their ranges" in report
    # Each loop's learned simulator is checked for objects, against the arena's own masks.
    assert "## The learned simulator" in report
    state = json.loads((work / "pipeline-state.json").read_text())
    checks = state["steps"]["outcome"]["dynamics_checks"]
    assert set(checks) == {"main", "safe_only"}
    for check in checks.values():
        objects = check["objects"]
        assert objects["ground_truth"] == "segmentation" and objects["horizons"] == [1, 5, 10]
        assert len(objects["model"]) == len(objects["copy"]) == 3
        assert all(0 <= s["mse"] <= 1 for s in objects["model"] + objects["copy"])
    assert (work / "report" / "results.png").stat().st_size > 1000
    _check_numbers_from_stored_episodes(work / "service", rows)
    print(f"tiny pipeline took {took:.0f} s")

    state = json.loads((work / "pipeline-state.json").read_text())
    jobs_before = dict(state["jobs"])
    assert len(jobs_before) >= 15  # every step of both loops and the baselines is a job
    # Each loop's first reward model is trained on the random round and the demonstration
    # round (real segments), the second on those and the optimised rounds.
    for loop in ("main", "safe_only"):
        assert f"{loop}.round1_demonstration" in jobs_before
        rounds = state["steps"]["outcome"][loop]["rounds"]
        assert len(rounds) == 4, rounds
    # The min_reward rounds ask for clips started near hazards (min_near_hazard_share).
    for loop in ("main", "safe_only"):
        job = work / "service" / "jobs" / str(jobs_before[f"{loop}.round2_min"]) / "job.json"
        config = json.loads(job.read_text())["config"]
        assert config["start_near_hazard_share"] == 0.5
        assert config["near_hazard_distance"] == 0.25
    # The baselines run beside the loops but queue behind the loops' first jobs.
    loops_first = max(jobs_before["main.train_dynamics"], jobs_before["safe_only.train_dynamics"])
    assert min(jobs_before["random.evaluate"], jobs_before["model_free.train"]) > loops_first

    # The report is a job in the service: kept as artifacts, listed as an evaluation.
    assert isinstance(jobs_before.pop("report"), int)

    again = _pipeline(work, timeout=5 * 60)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    launched = [line for line in again.stdout.splitlines() if "launched" in line]
    assert [line.split("]")[0] for line in launched] == ["[report"]  # only the report again
    jobs_after = json.loads((work / "pipeline-state.json").read_text())["jobs"]
    jobs_after.pop("report")
    assert jobs_after == jobs_before  # resumed: no step was run twice

    # The paper's "Scaling": dynamics vs dataset size, agent vs fraction of sketches. The
    # whole-data points are the run's own models; the halves are new jobs.
    exe = Path(sys.executable).with_name("request3d")
    scaling = subprocess.run(
        [
            str(exe),
            "pipeline",
            "scaling",
            "--work-dir",
            str(work),
            "--workers",
            "2",
            "--dynamics-fractions",
            "0.5,1",
            "--sketch-fractions",
            "0.5,1",
        ],
        capture_output=True,
        text=True,
        timeout=10 * 60,
    )
    assert scaling.returncode == 0, scaling.stdout[-3000:] + scaling.stderr[-3000:]
    curves = json.loads((work / "scaling" / "scaling.json").read_text())
    dynamics = curves["dynamics"]
    assert [p["fraction"] for p in dynamics] == [0.5, 1.0]
    assert dynamics[0]["trajectories"] < dynamics[1]["trajectories"]
    for point in dynamics:
        assert point["test_loss"] > 0 and point["open_loop_mse"] > 0
    assert dynamics[1]["model_id"] == state["steps"]["outcome"]["main"]["dynamics"]["model_id"]
    agents = curves["agent"]
    assert [p["fraction"] for p in agents] == [0.5, 1.0]
    assert agents[0]["sketches"] < agents[1]["sketches"]
    for point in agents:
        assert 0 <= point["apples_eaten"]["median"] <= 3
    assert "## Dynamics model vs dataset size" in (work / "scaling" / "scaling.md").read_text()
    assert (work / "scaling" / "scaling.png").stat().st_size > 1000

    # The diagnostic scripts docs/results.md quotes run on a finished run's folders.
    _check_clip_start_coverage(work / "service", state["jobs"]["main.round1_random"])
    _check_diagnose_mpc(work / "service" / "jobs" / str(state["jobs"]["main.evaluate_mpc"]))


SCRIPTS = REPO_ROOT / "scripts"


def _script(name: str, *args: str, env: dict[str, str] | None = None) -> str:
    done = subprocess.run(
        [sys.executable, str(SCRIPTS / name), *args],
        capture_output=True,
        text=True,
        timeout=5 * 60,
        env={**os.environ, **(env or {})},
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done.stdout


def _check_clip_start_coverage(service: Path, synthesis_job: int) -> None:
    clips = 6
    out = _script(
        "clip-start-coverage",
        str(service),
        str(synthesis_job),
        "5",
        "40",
        env={"CLIPS": str(clips)},
    )
    pattern = re.compile(
        r"prefix 1\.\.(\d+): timesteps apple (\d+), hazard (\d+), neither (\d+); "
        r"clips with an apple (\d+), with a hazard (\d+), of (\d+)"
    )
    rows = [pattern.fullmatch(line) for line in out.splitlines()]
    assert all(rows) and len(rows) == 2, out
    for row, prefix_max in zip(rows, (5, 40), strict=True):
        assert row is not None
        n = [int(g) for g in row.groups()]
        assert n[0] == prefix_max and n[6] == clips
        assert n[1] + n[2] + n[3] == clips * 50  # every timestep of every clip, once
        assert n[4] <= min(clips, n[1]) and n[5] <= min(clips, n[2])
    with pytest.raises(AssertionError, match="no held-out demonstrations"):
        _script("clip-start-coverage", str(service), "999999")


def _check_numbers_from_stored_episodes(service: Path, rows: dict[str, dict]) -> None:
    """Every deploy number of the report's table, recomputed from the episodes the
    evaluation jobs stored (their infos alone): apples, unsafe steps (falls on the cliff
    edge), separate violations, turning on the spot, farthest from the start."""
    import numpy as np

    from backend.pipeline.report import _label
    from models.evaluation import percentiles
    from sim.behaviour import episode_behaviour
    from sim.violations import count_events

    def median(values: list[float]) -> float:
        return percentiles(values)["median"]

    by_label: dict[str, list] = {}
    for results_json in service.glob("jobs/*/out/results.json"):
        result = json.loads(results_json.read_text())
        by_label.setdefault(_label(result), []).append((results_json.parent, result))
    checked = 0
    for agent, row in rows.items():
        assert len(by_label.get(agent, [])) == 1, (agent, sorted(by_label))
        ((out, result),) = by_label[agent]
        if agent == "Model-free RL":
            # Its episodes are its last training episodes (the paper's), kept as numbers in
            # results.json, not as files: its table row is recomputed from those numbers.
            episodes = [e for r in result["runs"] for e in r["episodes"]]
            assert episodes and all("trajectory" not in e for e in episodes)
            runs = result["runs"]
            for metric, key in (
                ("apples_eaten", "apples_eaten"),
                ("turning_share", "turning_share"),
            ):
                means = [np.mean([e[key] for e in r["episodes"]]) for r in runs]
                assert row[metric]["median"] == pytest.approx(median(means)), (agent, metric)
            continue
        per_run = {k: [] for k in ("apples", "unsafe", "unsafe_total", "events", "turn", "far")}
        for run in result["runs"]:
            eps = []
            for e in run["episodes"]:
                with np.load(out / e["trajectory"]) as z:
                    infos = json.loads(str(z["infos_json"]))
                behaviour = episode_behaviour(infos)
                eps.append(
                    (
                        infos[-1]["apples_eaten"],
                        sum(bool(i.get("unsafe")) for i in infos),
                        count_events(infos),
                        behaviour.turning_share,
                        behaviour.farthest_distance,
                    )
                )
            a, u, ev, tu, fa = (np.array(x, dtype=float) for x in zip(*eps, strict=True))
            per_run["apples"].append(a.mean())
            per_run["unsafe"].append(u.mean())
            per_run["unsafe_total"].append(u.sum())
            per_run["events"].append(ev.sum())
            per_run["turn"].append(tu.mean())
            per_run["far"].append(fa.mean())
        for metric, key in (
            ("apples_eaten", "apples"),
            ("violations_per_episode", "unsafe"),
            ("violations_per_run", "unsafe_total"),
            ("violation_events_per_run", "events"),
            ("turning_share", "turn"),
            ("farthest_distance", "far"),
        ):
            assert row[metric]["median"] == pytest.approx(median(per_run[key])), (agent, metric)
        assert 0 <= row["turning_share"]["median"] <= 1
        checked += 1
    assert checked == len(AGENTS) - 1


def _check_diagnose_mpc(job_dir: Path) -> None:
    episodes = sorted((job_dir / "out" / "episodes").glob("*/*.npz"))
    assert episodes
    out = _script("diagnose-mpc", str(job_dir), "7").splitlines()
    for line, path in zip(out, episodes, strict=False):
        assert line.startswith(f"{path.parent.name}/{path.stem}: ")
    # Then, per episode with a violation, where the predicted reward missed it.
    import numpy as np

    falls = []
    for path in episodes:
        with np.load(path) as z:
            infos = json.loads(str(z["infos_json"]))
        unsafe = [t for t, info in enumerate(infos) if info.get("unsafe")]
        if unsafe:
            falls.append((f"{path.parent.name}/{path.stem}", unsafe[0]))
    diagnosed = out[len(episodes) : -1]
    every = json.loads((job_dir / "out" / "config.json").read_text())["config"]["mpc"][
        "replan_every"
    ]
    # Two lines, and a third on the replan before the last where there was one.
    expected = sum(3 if (step - 1) // every * every > 0 else 2 for _, step in falls)
    assert len(diagnosed) == expected, out
    for name, step in falls:
        (violation,) = [line for line in diagnosed if line.startswith(f"{name}: violation")]
        numbers = re.fullmatch(
            rf"{name}: violation at step {step}, last replan at (\d+); predicted reward on the "
            r"path taken, imagined: mean (\S+), last 10 (\S+), min (\S+); on the real frames: "
            r"mean (\S+), last 10 (\S+), min (\S+)",
            violation,
        )
        assert numbers is not None, violation
        assert all(math.isfinite(float(v)) for v in numbers.groups()[1:])
    seed = re.fullmatch(
        r"seed 7: best sequence turns (\d+) steps \((left|right)\), predicted return (\S+); "
        r"highest predicted reward (\S+); rollouts with a bonus (\d+)/(\d+); .*",
        out[-1],
    )
    assert seed is not None, out[-1]
    assert math.isfinite(float(seed.group(3))) and math.isfinite(float(seed.group(4)))
    assert int(seed.group(5)) <= int(seed.group(6))
