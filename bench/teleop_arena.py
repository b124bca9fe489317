"""An arena process's CPU per teleop frame, split by phase, beside the bare arena step.

``bench/teleop_load.py`` measures the whole server under load; on a shared 2-core machine
its CPU per frame moves with everyone else's load. This runs the real tick loop
(``backend.teleop.arena.Arena``, its storage thread writing to a SQLite file) in this
process with ``--sessions`` real-time sessions, and a child process in the web process's
place: it reads every message and changes each session's held keys every 100-300 ms as the
load generator's clients do. Reported per frame: the process's CPU (all threads), and per
phase the CPU of the thread that ran it (``time.thread_time_ns``): the arena step (physics,
task, first-person render), the JPEG (colour conversion and encode), the send to the web
process, the rest of the tick loop (recording, header, scheduling, ``select``), and the
storage thread; beside it the bare step (``bench/sim_speed.py``'s loop) timed in this
process before and after, so the ratio compares like with like::

    .venv/bin/python bench/teleop_arena.py --sessions 10,25 --seconds 8
"""

from __future__ import annotations

import argparse
import gc
import json
import multiprocessing
import os
import random
import resource
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))

from common import cpu_model  # noqa: E402  (bench/common.py)
from sim_speed import time_arena  # noqa: E402

import sim  # noqa: E402,F401  (sets MUJOCO_GL before anything opens a GL context)
from backend.teleop import arena as arena_module  # noqa: E402
from backend.teleop import ipc  # noqa: E402
from backend.teleop.protocol import encode_input  # noqa: E402


def _web(sock: socket.socket, sids: list[int], warmup: float, seconds: float, q) -> None:
    """The web process's part: read everything, send key changes, count frames measured."""
    rng = random.Random(0)
    unpacker = ipc.Unpacker()
    start = time.monotonic()
    measure_from, measure_to = start + warmup, start + warmup + seconds
    seq = dict.fromkeys(sids, 0)
    next_change = {sid: start + rng.uniform(0.1, 0.3) for sid in sids}
    frames = 0
    sock.settimeout(0.005)
    while (now := time.monotonic()) < measure_to:
        try:
            data = sock.recv(1 << 20)
        except TimeoutError:
            data = b""
        now = time.monotonic()
        for kind, _, _ in unpacker.feed(data):
            if kind == ipc.FRAME and measure_from <= now:
                frames += 1
        for sid in sids:
            if now >= next_change[sid]:
                seq[sid] += 1
                sock.sendall(ipc.pack(ipc.INPUT, sid, encode_input(seq[sid], rng.randrange(16))))
                next_change[sid] = now + rng.uniform(0.1, 0.3)
    q.put(frames)
    sock.close()


class Phases:
    """CPU nanoseconds per phase, from the thread that ran it."""

    def __init__(self) -> None:
        self.ns: dict[str, int] = {}
        self.on = False

    def wrap(self, name: str, fn):  # noqa: ANN001, ANN201
        def timed(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
            if not self.on:
                return fn(*args, **kwargs)
            t = time.thread_time_ns()
            try:
                return fn(*args, **kwargs)
            finally:
                self.ns[name] = self.ns.get(name, 0) + time.thread_time_ns() - t

        return timed


def _database(path: Path, users: int) -> str:
    from backend.core.db import make_engine, make_sessionmaker, transaction
    from backend.tables import Base, Role, User

    url = f"sqlite:///{path}"
    engine = make_engine(url)
    Base.metadata.create_all(engine)
    with transaction(make_sessionmaker(engine)) as db:
        for i in range(users):
            db.add(User(username=f"bench{i}", role=Role.contractor))
    engine.dispose()
    return url


def run(variant: str, sessions: int, warmup: float, seconds: float, tmp: Path) -> dict:
    """One measurement with ``sessions`` real-time sessions."""
    import cv2

    phases = Phases()
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    for s in (ours, theirs):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    arena = arena_module.Arena(theirs)
    # Phases: wrapped on the instance and the module the tick loop calls through.
    make_env = arena._env

    def env_for(v: str):  # noqa: ANN202
        env = make_env(v)
        if not hasattr(env, "_bench_wrapped"):
            env.step = phases.wrap("arena step (physics, task, render)", env.step)
            env._bench_wrapped = True
        return env

    arena._env = env_for
    # Before frames were queued per burst, each was sent in the tick (Arena.send).
    send_in_tick = not hasattr(arena, "flush")
    if send_in_tick:
        arena.send = phases.wrap("send to the web process", arena.send)
    else:
        arena.flush = phases.wrap("send to the web process", arena.flush)
    real_cv2 = cv2.imencode, cv2.cvtColor
    cv2.imencode = phases.wrap("JPEG (convert + encode)", cv2.imencode)
    cv2.cvtColor = phases.wrap("JPEG (convert + encode)", cv2.cvtColor)
    tick = phases.wrap("tick loop in all", arena._tick)
    arena._tick = tick
    config = {
        "database_url": _database(tmp / f"bench-{sessions}.db", sessions),
        "artifacts_dir": str(tmp / "artifacts"),
        "tick_hz": 60,
        "jpeg_quality": 80,
        "spare_arena_seconds": 600.0,
    }
    arena._handle(ipc.CONFIG, 0, json.dumps(config).encode())
    store = arena.storage._store
    arena.storage._store = phases.wrap("storage thread (episodes)", store)
    sids = list(range(1, sessions + 1))
    for sid in sids:
        spec = {"variant": variant, "mode": "realtime", "user_id": sid, "episodes_recorded": 0}
        arena._handle(ipc.OPEN, sid, json.dumps(spec).encode())
    ctx = multiprocessing.get_context("fork")
    q = ctx.Queue()
    web = ctx.Process(target=_web, args=(ours, sids, warmup, seconds, q))
    web.start()
    ours.close()
    marks: list[tuple[float, float]] = []

    def mark() -> None:
        usage = resource.getrusage(resource.RUSAGE_SELF)
        marks.append((time.monotonic(), usage.ru_utime + usage.ru_stime))
        phases.on = len(marks) == 1
        if len(marks) == 1:
            phases.ns.clear()

    gc_started: list[int] = []

    def gc_timer(phase: str, info: dict) -> None:  # CPU of the collector, in any phase
        if phase == "start":
            gc_started.append(time.thread_time_ns())
        elif gc_started and phases.on:
            name = f"garbage collector, generation {info['generation']} (inside the above)"
            phases.ns[name] = phases.ns.get(name, 0) + time.thread_time_ns() - gc_started.pop()
        elif gc_started:
            gc_started.pop()

    gc.callbacks.append(gc_timer)
    timers = [threading.Timer(warmup, mark), threading.Timer(warmup + seconds, mark)]
    for t in timers:
        t.start()
    arena._read(0.0)  # the loop starts from what is there
    arena.run()  # until the web side closes its socket
    frames = q.get(timeout=30)
    web.join()
    for t in timers:
        t.join()
    gc.callbacks.remove(gc_timer)
    cv2.imencode, cv2.cvtColor = real_cv2
    theirs.close()
    (t0, c0), (t1, c1) = marks
    ms = {name: ns / 1e6 / max(frames, 1) for name, ns in phases.ns.items()}
    total = (c1 - c0) * 1e3 / max(frames, 1)
    return {
        "sessions": sessions,
        "frames": frames,
        "expected": int(sessions * 60 * seconds),
        "cpu_ms_per_frame": total,
        "phases": ms,
        "send_in_tick": send_in_tick,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sessions", default="10,25", help="session counts, comma-separated")
    parser.add_argument("--seconds", type=float, default=8.0, help="measured seconds per count")
    parser.add_argument("--warmup", type=float, default=2.0, help="unmeasured seconds per count")
    parser.add_argument("--variant", default="cliff-small")
    args = parser.parse_args()
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} cores; 1-min load {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    bare = [time_arena(args.variant, 2000, 3, True)[1]]
    rows = []
    with tempfile.TemporaryDirectory(prefix="teleop-arena-") as tmp:
        for n in (int(x) for x in args.sessions.split(",")):
            rows.append(run(args.variant, n, args.warmup, args.seconds, Path(tmp)))
    bare.append(time_arena(args.variant, 2000, 3, True)[1])
    step = sum(bare) / 2
    print(f"bare step, CPU ms (before / after the rows): {bare[0]:.3f} / {bare[1]:.3f}")
    for r in rows:
        print(
            f"\n{r['sessions']} sessions: {r['frames']} of {r['expected']} frames, "
            f"{r['cpu_ms_per_frame']:.3f} ms of CPU per frame = "
            f"{r['cpu_ms_per_frame'] / step:.2f}x the bare step; by phase (ms per frame):"
        )
        ph = dict(r["phases"])
        loop = ph.pop("tick loop in all", 0.0)
        send = ph.get("send to the web process", 0.0)
        step_jpeg = ph.get("arena step (physics, task, render)", 0.0) + ph.get(
            "JPEG (convert + encode)", 0.0
        )
        in_tick = step_jpeg + (send if r["send_in_tick"] else 0.0)
        ph["rest of the tick (recording, header, scheduling)"] = max(0.0, loop - in_tick)
        outside = r["cpu_ms_per_frame"] - loop - ph.get("storage thread (episodes)", 0.0)
        if not r["send_in_tick"]:
            outside -= send
        ph["outside the ticks (select, reads, spares)"] = max(0.0, outside)
        for name, v in sorted(ph.items(), key=lambda kv: -kv[1]):
            print(f"  {v:.3f}  {name}")
    print(f"1-min load after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
