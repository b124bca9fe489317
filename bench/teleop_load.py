"""N concurrent teleop contractors at 60 Hz against a real `request3d serve`.

For each N it connects N WebSocket clients (one contractor account each), lets them warm up,
then for ``--seconds`` every client changes its held keys every 100-300 ms as a person does
and records, per frame, when it arrived. Reported per N:

- late ticks: frames that arrived more than one tick period (16.7 ms) after their place on
  the 60 Hz schedule (read from the frames right after them, see :func:`count_late`: a
  constant delay is not counted, a stall counts the frames it held up), plus steps the
  client never got (replaced in its latest-frame slot), plus ticks that never ran (fewer
  frames than N x seconds x 60 because the arena fell behind and skipped);
- input-to-frame latency: from sending input ``seq`` to receiving the first frame whose
  header says it applied ``seq`` (or a later input); p50, p95, p99.

The largest N with under 1% late ticks is the result. Usage::

    .venv/bin/python bench/teleop_load.py --clients 10,20,30,40,50,60 --seconds 10

Clients run in ``--client-procs`` processes (default 1) on the same machine as the server,
so they compete with it for the cores; that is part of what is measured. Beside each N a
probe process (``bench/noise.py``) measures how late the machine wakes a process that only
sleeps: where that alone is more than 20 ms late about once a second, a 60 Hz loop cannot
stay under 1% late ticks on it whatever the server does, and the table says so.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import os
import random
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO))

from common import cpu_model  # noqa: E402  (bench/common.py)
from noise import LATE_MS, WakeupProbe  # noqa: E402  (bench/noise.py)

from backend.teleop.protocol import HEADER, encode_input  # noqa: E402

PERIOD = 1 / 60


ANCHOR_FRAMES = 30  # how far ahead (frames) a late frame's schedule is looked for


def count_late(arrivals: dict[int, float], period: float = PERIOD) -> tuple[int, int, int]:
    """(late, on time, missing) for one episode's frames, given step -> arrival time.

    A frame is late when it arrived more than one ``period`` after its place on the 60 Hz
    schedule, and its place is read from the frames right after it: the earliest of
    ``arrival - step * period`` over this frame and the next ``ANCHOR_FRAMES``. So a stall
    counts the frames it delayed (a frame held 25 ms is late; the one sent right after it,
    back on schedule, is not), a constant delay counts nothing, and when the arena skips
    ticks after falling behind (it then resumes on its grid, so every later frame sits a
    whole number of periods further along) the frames after the skip are not counted late;
    the skipped ticks themselves are counted by the caller, as frames that never came.
    Missing: steps inside the episode's range that never arrived (dropped from the
    latest-frame slot because a newer frame replaced them).
    """
    if not arrivals:
        return 0, 0, 0
    ordered = sorted(arrivals.items())
    offsets = [at - step * period for step, at in ordered]
    late = 0
    for i, offset in enumerate(offsets):
        if offset - min(offsets[i : i + ANCHOR_FRAMES + 1]) > period:
            late += 1
    first, last = ordered[0][0], ordered[-1][0]
    return late, len(ordered) - late, (last - first + 1) - len(ordered)


async def _client(url: str, token: str, warmup: float, seconds: float, seed: int) -> dict:
    from websockets.asyncio.client import connect

    rng = random.Random(seed)
    arrivals: dict[tuple[int, int], float] = {}  # (episode, step) -> arrival time
    sent: dict[int, float] = {}
    latencies: list[float] = []
    pending: list[int] = []  # seqs not yet seen applied, oldest first
    async with connect(
        url, additional_headers={"Authorization": f"Bearer {token}"}, open_timeout=60
    ) as ws:
        json.loads(await ws.recv())  # hello
        start = time.monotonic()
        measure_from, stop_at = start + warmup, start + warmup + seconds
        seq = 0
        next_input = start

        async def receive() -> None:
            async for message in ws:
                now = time.monotonic()
                if isinstance(message, str):  # hello, episode_end: nothing to time
                    continue
                _, _, episode, step, last_seq, _, _, _ = HEADER.unpack_from(message)
                if now >= measure_from:
                    arrivals[(episode, step)] = now
                while pending and pending[0] <= last_seq:
                    s = pending.pop(0)
                    if sent[s] >= measure_from:
                        latencies.append(now - sent[s])

        task = asyncio.create_task(receive())
        while time.monotonic() < stop_at:
            now = time.monotonic()
            if now >= next_input:
                seq += 1
                keys = rng.choice([0b0001, 0b0011, 0b1001, 0b0010, 0b1000, 0b0000, 0b0101])
                sent[seq] = time.monotonic()
                pending.append(seq)
                await ws.send(encode_input(seq, keys))
                next_input = now + rng.uniform(0.1, 0.3)
            await asyncio.sleep(max(0.0, min(next_input, stop_at) - time.monotonic()))
        task.cancel()
    late = on_time = missing = 0
    by_episode: dict[int, dict[int, float]] = {}
    for (episode, step), at in arrivals.items():
        by_episode.setdefault(episode, {})[step] = at
    for steps in by_episode.values():
        counts = count_late(steps)
        late, on_time, missing = late + counts[0], on_time + counts[1], missing + counts[2]
    return {
        "late": late,
        "on_time": on_time,
        "missing": missing,
        "latencies": latencies,
    }


def _client_process(url: str, tokens: list[str], warmup: float, seconds: float, q) -> None:
    async def run() -> list[dict]:
        return await asyncio.gather(
            *(_client(url, t, warmup, seconds, i) for i, t in enumerate(tokens))
        )

    start = time.process_time()
    results = asyncio.run(run())
    for r in results:
        r["client_cpu"] = (time.process_time() - start) / len(results)
    q.put(results)


def _cpu_seconds(pid: int, *, own: bool = False) -> float:
    """User + system CPU seconds of a process and its live descendants (Linux /proc);
    with ``own``, of the process alone."""
    ticks = os.sysconf("SC_CLK_TCK")
    children: dict[int, list[int]] = {}
    stats: dict[int, float] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(entry))
        stats[int(entry)] = (int(fields[11]) + int(fields[12])) / ticks
    if own:
        return stats.get(pid, 0.0)
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        total += stats.get(p, 0.0)
        todo += children.get(p, [])
    return total


def run_level(
    url: str, tokens: list[str], warmup: float, seconds: float, procs: int, server_pid: int
) -> dict:
    """Run len(tokens) clients at once; returns the aggregate numbers."""
    ctx = multiprocessing.get_context("spawn")
    load_before = os.getloadavg()[0]
    q = ctx.Queue()
    shares = [tokens[i::procs] for i in range(procs) if tokens[i::procs]]
    workers = [
        ctx.Process(target=_client_process, args=(url, share, warmup, seconds, q))
        for share in shares
    ]
    for w in workers:
        w.start()
    time.sleep(warmup)
    cpu_start, wall_start = _cpu_seconds(server_pid), time.monotonic()
    web_start = _cpu_seconds(server_pid, own=True)
    with WakeupProbe() as probe:
        time.sleep(seconds)
    assert probe.result is not None
    elapsed = time.monotonic() - wall_start
    server_cpu = (_cpu_seconds(server_pid) - cpu_start) / elapsed
    web_cpu = (_cpu_seconds(server_pid, own=True) - web_start) / elapsed
    results = [r for _ in workers for r in q.get(timeout=warmup + seconds + 120)]
    for w in workers:
        w.join()
    # Ticks that did not happen on time: frames late or dropped, and ticks that never ran
    # because the arena fell behind (fewer frames than n x seconds x 60).
    expected = int(len(tokens) * seconds * 60)
    received = sum(r["late"] + r["on_time"] + r["missing"] for r in results)
    late = sum(r["late"] + r["missing"] for r in results) + max(0, expected - received)
    total = max(expected, received)
    lat = np.array([x for r in results for x in r["latencies"]]) * 1e3
    frames_per_s = max(received, 1) / seconds
    return {
        "server_ms_per_frame": server_cpu * 1e3 / frames_per_s,
        "arena_ms_per_frame": (server_cpu - web_cpu) * 1e3 / frames_per_s,
        "clients": len(tokens),
        "ticks": received,
        "late_fraction": late / total if total else 1.0,
        "missing": sum(r["missing"] for r in results),
        "expected_ticks": expected,
        "p50": float(np.percentile(lat, 50)) if len(lat) else float("nan"),
        "p95": float(np.percentile(lat, 95)) if len(lat) else float("nan"),
        "p99": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "inputs": len(lat),
        "server_cores": server_cpu,
        "web_cores": web_cpu,
        "client_cores": sum(r["client_cpu"] for r in results) / (warmup + seconds),
        "load": (load_before, os.getloadavg()[0]),
        "probe": probe.result.as_dict(),
    }


def bare_step_ms(variant: str) -> float:
    """CPU ms of one bare arena step with its frame (``bench/sim_speed.py``'s loop), in a
    fresh process so that it runs beside the server as the arena processes do."""
    import subprocess

    code = (
        "import sys; sys.path[:0] = [sys.argv[1], sys.argv[1] + '/bench']; "
        "from sim_speed import time_arena; "
        "print(time_arena(sys.argv[2], 2000, 3, True)[1])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(REPO), variant],
        check=True,
        capture_output=True,
        text=True,
        env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
    )
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", default="10,20,30,40,50,60", help="N values, comma-separated")
    parser.add_argument("--seconds", type=float, default=10.0, help="measured seconds per N")
    parser.add_argument("--warmup", type=float, default=3.0, help="unmeasured seconds per N")
    parser.add_argument("--client-procs", type=int, default=1, help="client processes")
    parser.add_argument("--variant", default="cliff-small")
    parser.add_argument("--database-url", default=None, help="default: SQLite (embedded)")
    parser.add_argument("--processes", type=int, default=None, help="teleop_processes")
    parser.add_argument(
        "--bare",
        action="store_true",
        help="also time the bare arena step (bench/sim_speed.py's loop) before and after, "
        "and give each row's CPU per frame as a multiple of it",
    )
    args = parser.parse_args()
    levels = [int(x) for x in args.clients.split(",")]

    from support.server import start_server, stop_server

    from backend.accounts import create_token
    from backend.core.config import Settings
    from backend.core.db import make_engine, make_sessionmaker, transaction
    from backend.tables import Role, User

    data = Path(tempfile.mkdtemp(prefix="teleop-bench-"))
    env = {"REQUEST3D_TELEOP_MAX_SESSIONS": str(max(levels) + 10)}
    if args.processes:
        env["REQUEST3D_TELEOP_PROCESSES"] = str(args.processes)
    server = start_server(
        data / "data", database_url=args.database_url, args=("--no-worker",), extra_env=env
    )
    try:
        settings = Settings(
            data_dir=data / "data",
            database_url=args.database_url,
            secret_key="bench-hT2q9ZkVd0xLw7NfR3mBc8YpGs5JaE1uQ6oIiK4tWzXe",
        )
        engine = make_engine(settings.resolved_database_url)
        tokens = []
        with transaction(make_sessionmaker(engine)) as s:
            for i in range(max(levels)):
                user = User(username=f"bench{i}", role=Role.contractor)
                s.add(user)
                s.flush()
                tokens.append(create_token(s, user=user, scopes=["write"])[1])
        engine.dispose()
        url = server.url.replace("http://", "ws://") + f"/ws/teleop?variant={args.variant}"
        rows = []
        print(f"machine: {cpu_model()}, {os.cpu_count()} cores; load {os.getloadavg()[0]:.2f}")
        bare = [bare_step_ms(args.variant)] if args.bare else []
        # Start the arena processes (MuJoCo, EGL) before anything is measured.
        procs = args.processes or os.cpu_count() or 1
        run_level(url, tokens[:procs], 2.0, 1.0, 1, server.process.pid)
        print(
            "| contractors | late ticks | p50 ms | p95 ms | p99 ms | frames received "
            "| server CPU (cores): web + arenas | server CPU ms per frame | client CPU (cores) "
            f"| load avg | probe wake-ups > {LATE_MS:g} ms late (per s) "
            "| CPU ms per frame received: server, arenas |"
        )
        print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for n in levels:
            r = run_level(
                url, tokens[:n], args.warmup, args.seconds, args.client_procs, server.process.pid
            )
            rows.append(r)
            per_frame = r["server_cores"] * 1e3 / (n * 60)
            print(
                f"| {n} | {r['late_fraction'] * 100:.2f}% | {r['p50']:.1f} | {r['p95']:.1f} "
                f"| {r['p99']:.1f} | {r['ticks']} of {r['expected_ticks']} "
                f"| {r['server_cores']:.2f}: {r['web_cores']:.2f} + "
                f"{r['server_cores'] - r['web_cores']:.2f} | {per_frame:.2f} "
                f"| {r['client_cores']:.2f} "
                f"| {r['load'][0]:.1f} → {r['load'][1]:.1f} "
                f"| {r['probe']['late']} ({r['probe']['late_per_second']:.1f}) "
                f"| {r['server_ms_per_frame']:.3f}, {r['arena_ms_per_frame']:.3f} |",
                flush=True,
            )
        if args.bare:
            bare.append(bare_step_ms(args.variant))
            step = sum(bare) / len(bare)
            print(
                f"\nbare step ({args.variant}, CPU ms per step, before / after the rows): "
                f"{bare[0]:.3f} / {bare[1]:.3f}; CPU per frame received as a multiple of "
                "their mean, server (arenas):"
            )
            for r in rows:
                print(
                    f"  {r['clients']} contractors: {r['server_ms_per_frame'] / step:.2f}x "
                    f"({r['arena_ms_per_frame'] / step:.2f}x)"
                )
        ok = [r for r in rows if r["late_fraction"] < 0.01]
        if ok:
            best = max(ok, key=lambda r: r["clients"])
            print(
                f"\nlargest N with <1% late ticks: {best['clients']} "
                f"(p99 input-to-frame {best['p99']:.1f} ms)"
            )
        else:
            print("\nno N had <1% late ticks")
        print(f"load average after: {os.getloadavg()[0]:.2f}")
    finally:
        stop_server(server)


if __name__ == "__main__":
    main()
