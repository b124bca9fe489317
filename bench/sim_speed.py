"""Steps per second of every arena variant, beside Gymnasium's Ant-v5 rendering at 96x72.

Each arena step is ``env.step`` with its first-person 96x72 frame (resets at episode ends are
included, as in real use); each Ant-v5 step is ``env.step`` plus ``env.render()`` with
``render_mode="rgb_array", width=96, height=72``. By default the process is pinned to one
CPU core. Two rates per environment: steps per CPU-second of the process (what one core of
its own gives; on a shared machine the steadier figure, and the one the goal is judged on)
and steps per wall-clock second (the best of ``--repeats`` runs: the least disturbed one).
Goal (issue 3): at least 2000 arena steps/s per core with rendering.

    .venv/bin/python bench/sim_speed.py                 # print the table
    .venv/bin/python bench/sim_speed.py --write-docs    # and record it in docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

from common import cpu_model  # bench/common.py

import sim  # sets MUJOCO_GL / LP_NUM_THREADS before anything opens a GL context
from sim.random_actions import sample_actions

DOCS = Path(__file__).resolve().parent.parent / "docs" / "benchmarks.md"
BEGIN, END = "<!-- sim_speed:begin -->", "<!-- sim_speed:end -->"
SECTION = "## Arena (sim)"
GOAL = 2000.0


def time_arena(name: str, steps: int, repeats: int, render: bool) -> tuple[float, float]:
    """(best steps/s by wall clock, least CPU ms per step) over ``repeats`` runs."""
    env = sim.make(name, render_observations=render)
    actions = sample_actions(0, steps, max_turn_actions=5, max_forward_actions=20)
    best = (0.0, float("inf"))
    try:
        env.reset(seed=0)
        for a in actions[:100]:  # warm up caches and the GL pipeline
            env.step(a)
        for r in range(repeats):
            env.reset(seed=r)
            episode = r
            wall, cpu = time.perf_counter(), time.process_time()
            for a in actions:
                _, _, terminated, truncated, _ = env.step(a)
                if terminated or truncated:
                    episode += repeats
                    env.reset(seed=episode)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            best = (max(best[0], steps / wall), min(best[1], 1e3 * cpu / steps))
    finally:
        env.close()
    return best


def time_ant(steps: int, repeats: int) -> tuple[float, float]:
    import gymnasium

    try:
        env = gymnasium.make("Ant-v5", render_mode="rgb_array", width=96, height=72)
    except ImportError as err:
        raise SystemExit(
            f"Gymnasium's MuJoCo environments could not be imported ({err}). They need the "
            "'gymnasium[mujoco]' extras; here that is just `pip install imageio`."
        ) from err
    best = (0.0, float("inf"))
    try:
        env.reset(seed=0)
        env.action_space.seed(0)
        actions = [env.action_space.sample() for _ in range(steps)]
        for a in actions[:10]:
            env.step(a)
            env.render()
        for r in range(repeats):
            env.reset(seed=r)
            wall, cpu = time.perf_counter(), time.process_time()
            for a in actions:
                _, _, terminated, truncated, _ = env.step(a)
                frame = env.render()
                if terminated or truncated:
                    env.reset()
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            assert frame.shape == (72, 96, 3)
            best = (max(best[0], steps / wall), min(best[1], 1e3 * cpu / steps))
    finally:
        env.close()
    return best


def table(rows: list[tuple[str, float, float, float | None]]) -> str:
    lines = [
        "| environment | steps per CPU-second | steps/s wall clock | CPU ms/step "
        "| steps per CPU-second, no first-person render |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, rate, cpu_ms, bare in rows:
        bare_s = f"{bare:,.0f}" if bare is not None else "n/a"
        per_cpu = 1e3 / cpu_ms
        digits = 0 if per_cpu >= 100 else 1
        lines.append(
            f"| {name} | {per_cpu:,.{digits}f} | {rate:,.{digits}f} | {cpu_ms:.3f} | {bare_s} |"
        )
    return "\n".join(lines)


def write_docs(block: str) -> None:
    """Put ``block`` between the markers of the arena section, leaving the rest alone."""
    text = DOCS.read_text() if DOCS.exists() else "# Benchmarks\n"
    marked = f"{BEGIN}\n{block}\n{END}"
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        text = head + marked + rest.split(END, 1)[1]
    elif SECTION in text:
        head, rest = text.split(SECTION, 1)
        text = f"{head}{SECTION}\n\n{marked}\n{rest}"
    else:
        text = text.rstrip("\n") + f"\n\n{SECTION}\n\n{marked}\n"
    DOCS.write_text(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="timed arena steps per run")
    parser.add_argument("--ant-steps", type=int, default=150, help="timed Ant-v5 steps per run")
    parser.add_argument("--repeats", type=int, default=5, help="runs per environment (best kept)")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one CPU core")
    parser.add_argument("--write-docs", action="store_true", help=f"record the table in {DOCS}")
    args = parser.parse_args()

    if not args.no_pin and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    import mujoco

    rows: list[tuple[str, float, float, float | None]] = []
    for name in sim.VARIANTS:
        rate, cpu_ms = time_arena(name, args.steps, args.repeats, render=True)
        _, bare_ms = time_arena(name, args.steps, args.repeats, render=False)
        rows.append((f"`{name}-v0`", rate, cpu_ms, 1e3 / bare_ms))
        print(f"{name:14s} {1e3 / cpu_ms:8.0f} steps/CPU-s {rate:8.0f} steps/s wall")
    ant_rate, ant_cpu = time_ant(args.ant_steps, args.repeats)
    rows.append(("Gymnasium `Ant-v5`, `rgb_array` 96x72", ant_rate, ant_cpu, None))
    print(f"{'Ant-v5':14s} {1e3 / ant_cpu:8.1f} steps/CPU-s {ant_rate:8.1f} steps/s wall")

    slowest = min(1e3 / r[2] for r in rows[:-1])
    slowest_wall = min(r[1] for r in rows[:-1])
    verdict = (
        f"Goal of {GOAL:,.0f} steps/s per core met by every variant (slowest {slowest:,.0f} "
        f"steps per CPU-second; {slowest_wall:,.0f} by the wall clock on this shared machine)."
        if slowest >= GOAL
        else f"Goal of {GOAL:,.0f} steps/s per core NOT met: slowest variant {slowest:,.0f} "
        f"steps per CPU-second ({slowest_wall:,.0f} by the wall clock)."
    )
    pin = "one pinned core" if not args.no_pin else f"{os.cpu_count()} cores, unpinned"
    block = "\n".join(
        [
            table(rows),
            "",
            f"Machine: {cpu_model()}, {os.cpu_count()} cores ({pin}); 1-min load average at "
            f"start {load:.2f} (the machine is shared). MuJoCo {mujoco.__version__}, "
            f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}, "
            f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS')}, Python "
            f"{platform.python_version()}. Arena: {args.steps} steps x {args.repeats} runs, "
            f"Ant-v5: {args.ant_steps} steps x {args.repeats} runs, best run kept.",
            "",
            f"Arena speed-up over Ant-v5 (slowest variant, CPU time): "
            f"{slowest * ant_cpu / 1e3:,.0f}x. {verdict}",
        ]
    )
    print()
    print(block)
    if args.write_docs:
        write_docs(block)
        print(f"\nrecorded in {DOCS}")


if __name__ == "__main__":
    main()
