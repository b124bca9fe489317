"""Sketch submissions per second and latency against a real `request3d serve`.

Runs the same load on SQLite and on PostgreSQL, one after the other, and prints them side
by side::

    .venv/bin/python bench/api_load.py --postgres postgresql+psycopg://postgres@127.0.0.1:5432/test

For each database it seeds contractors with API tokens, publishes clips and leases every clip
to every contractor directly in the database (so only submissions are timed), starts the real
server through the CLI on a free port, and has ``--concurrency`` clients submit sketches over
keep-alive HTTP/1.1 connections, either as fast as the server answers (closed loop: the
throughput) or, with ``--rate R``, at R submissions per second evenly spaced (open loop: the
latency at that load, measured from each submission's scheduled time so that queueing in
the client counts too; the issue's "300/s with p99 under 20 ms" is this). Each submission is a full
``POST /api/v1/clips/{id}/sketches`` with an ``Idempotency-Key``: bearer-token check, lease
check, insert, audit entry, commit (``synchronous=FULL`` on SQLite, ``synchronous_commit=on``
on PostgreSQL), then the 201. The client is a minimal asyncio HTTP client so that it takes
little of the CPU the server needs.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
import uuid
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # support.server: a real `request3d serve`

from common import cpu_model  # noqa: E402  (bench/common.py)
from noise import WakeupProbe  # noqa: E402  (bench/noise.py)
from support.server import start_server, stop_server  # noqa: E402

from backend.accounts import create_token, create_user  # noqa: E402
from backend.artifacts import ArtifactStore  # noqa: E402
from backend.core.db import make_engine, make_sessionmaker, transaction  # noqa: E402
from backend.migrate import upgrade  # noqa: E402
from backend.store.clips import publish_clips  # noqa: E402
from backend.tables import Role, SketchAssignment  # noqa: E402

SECRET = "bench-hT2q9ZkVd0xLw7NfR3mBc8YpGs5JaE1uQ6oIiK4tWzXe"


def seed(url: str, data_dir: Path, *, contractors: int, clips: int) -> list[tuple[str, list[int]]]:
    """Contractors with tokens, clips leased to all of them; returns (token, clip ids) each."""
    store = ArtifactStore(data_dir / "artifacts")
    frames = np.random.default_rng(0).integers(0, 256, (50, 72, 96, 3), dtype=np.uint8)
    digest = store.put_frames(frames)
    engine = make_engine(url)
    out = []
    try:
        with transaction(make_sessionmaker(engine)) as session:
            rows = publish_clips(
                session,
                round_id=None,
                clips=[
                    {"frames_artifact": digest, "length": 50, "sketches_wanted": contractors}
                    for _ in range(clips)
                ],
            )
            clip_ids = [c.id for c in rows]
            expires = datetime.now(UTC) + timedelta(hours=2)
            for i in range(contractors):
                user = create_user(
                    session, username=f"bench{i}", role=Role.contractor, password="b" * 12
                )
                _, token = create_token(session, user=user, scopes=["write"])
                session.add_all(
                    SketchAssignment(clip_id=c, contractor_id=user.id, expires_at=expires)
                    for c in clip_ids
                )
                out.append((token, clip_ids))
    finally:
        engine.dispose()
    return out


def _request(port: int, token: str, clip_id: int, body: bytes) -> bytes:
    return (
        f"POST /api/v1/clips/{clip_id}/sketches HTTP/1.1\r\n"
        f"Host: 127.0.0.1:{port}\r\nAuthorization: Bearer {token}\r\n"
        f"Idempotency-Key: {uuid.uuid4().hex}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    ).encode() + body


async def _exchange(
    reader: asyncio.StreamReader, writer: asyncio.StreamWriter, data: bytes
) -> bool:
    """Send one request, read the whole response; True for a 201."""
    writer.write(data)
    status_line = await reader.readline()
    length = 0
    while (line := await reader.readline()) not in (b"\r\n", b""):
        name, _, value = line.decode().partition(":")
        if name.lower() == "content-length":
            length = int(value)
    await reader.readexactly(length)
    return b" 201 " in status_line


BODY = json.dumps({"values": [0.5] * 50, "time_spent_s": 30.0}).encode()


async def _client(
    port: int, token: str, clip_ids: list[int], count: int, latencies: list[float]
) -> int:
    """Closed loop: the next submission as soon as the previous one is answered."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    errors = 0
    try:
        for clip_id in clip_ids[:count]:
            data = _request(port, token, clip_id, BODY)
            start = time.perf_counter()
            ok = await _exchange(reader, writer, data)
            latencies.append(time.perf_counter() - start)
            errors += not ok
    finally:
        writer.close()
    return errors


def _summary(latencies: list[float], errors: int, elapsed: float) -> dict:
    ms = sorted(x * 1000 for x in latencies)
    return {
        "submissions": len(ms),
        "errors": errors,
        "seconds": elapsed,
        "per_second": len(ms) / elapsed,
        "p50_ms": statistics.median(ms),
        "p99_ms": ms[min(len(ms) - 1, int(len(ms) * 0.99))],
        "max_ms": ms[-1],
    }


async def _load(port: int, accounts: list[tuple[str, list[int]]], per_client: int) -> dict:
    """Closed loop: every account submits ``per_client`` sketches back to back."""
    latencies: list[float] = []
    start = time.perf_counter()
    errors = await asyncio.gather(
        *(_client(port, token, clips, per_client, latencies) for token, clips in accounts)
    )
    return _summary(latencies, sum(errors), time.perf_counter() - start)


async def _load_at_rate(
    port: int, accounts: list[tuple[str, list[int]]], total: int, rate: float
) -> dict:
    """Open loop: ``total`` submissions offered at ``rate`` per second, evenly spaced.

    Each submission's latency runs from its scheduled time, not from when a connection was
    free to send it, so a slow server cannot hide its queue by slowing the load down
    (no coordinated omission). One keep-alive connection per account; when every
    connection is busy a submission waits for the first free one, and that wait counts.
    """
    schedule: asyncio.Queue[float | None] = asyncio.Queue()
    latencies: list[float] = []
    errors = 0

    async def connection(token: str, clips: list[int]) -> None:
        nonlocal errors
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        clip_iter = iter(clips)
        try:
            while (due := await schedule.get()) is not None:
                ok = await _exchange(reader, writer, _request(port, token, next(clip_iter), BODY))
                latencies.append(time.perf_counter() - due)
                errors += not ok
        finally:
            writer.close()

    workers = [asyncio.create_task(connection(t, c)) for t, c in accounts]
    start = time.perf_counter()
    for i in range(total):
        due = start + i / rate
        delay = due - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        schedule.put_nowait(due)
    for _ in workers:
        schedule.put_nowait(None)
    await asyncio.gather(*workers)
    return _summary(latencies, errors, time.perf_counter() - start)


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_one(name: str, url: str, args: argparse.Namespace) -> dict:
    """Seed, start, warm up, measure, stop; returns the measurement."""
    data_dir = Path(tempfile.mkdtemp(prefix=f"r3d-bench-{name}-"))
    upgrade(url)
    # Open loop hands submissions to whichever connection is free, so any account may need
    # a clip for every one of them.
    clips = args.warmup + (args.requests if args.rate else args.requests // args.concurrency) + 1
    accounts = seed(url, data_dir, contractors=args.concurrency, clips=clips)
    server = start_server(
        data_dir,
        database_url=url,
        args=("--no-worker",),
        extra_env={"REQUEST3D_SECRET_KEY": SECRET},
        timeout=120,
    )
    port, proc = server.port, server.process
    try:
        warm = [(t, c[: args.warmup]) for t, c in accounts]
        asyncio.run(_load(port, warm, args.warmup))
        timed = [(t, c[args.warmup :]) for t, c in accounts]
        cpu_before = _cpu_seconds(proc.pid)
        with WakeupProbe() as probe:
            if args.rate:
                result = asyncio.run(_load_at_rate(port, timed, args.requests, args.rate))
            else:
                result = asyncio.run(_load(port, timed, args.requests // args.concurrency))
        assert probe.result is not None
        result["probe"] = probe.result.as_dict()
        result["probe_summary"] = probe.result.summary()
        result["server_cpu_ms"] = (
            (_cpu_seconds(proc.pid) - cpu_before) * 1000 / max(result["submissions"], 1)
        )
    finally:
        stop_server(server)
    result["database"] = name
    return result


def _fresh_postgres(base_url: str) -> tuple[str, callable]:
    url = make_url(base_url)
    name = f"r3d_bench_{uuid.uuid4().hex[:8]}"
    admin = create_engine(url.set(database="postgres"), isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return url.set(database=name).render_as_string(hide_password=False), drop


def main() -> None:
    """Parse arguments, run SQLite and PostgreSQL, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=3000, help="timed submissions per DB")
    parser.add_argument("--concurrency", type=int, default=8, help="concurrent clients")
    parser.add_argument("--warmup", type=int, default=25, help="untimed submissions per client")
    parser.add_argument(
        "--rate",
        type=float,
        default=None,
        help="open loop: offer this many submissions per second (latency from the scheduled "
        "time) over --concurrency connections; default: closed loop, as fast as answered",
    )
    parser.add_argument(
        "--postgres",
        default=os.environ.get("REQUEST3D_TEST_DATABASE_URL"),
        help="PostgreSQL server URL (a fresh database is created and dropped)",
    )
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    if args.rate is not None and args.rate <= 0:
        parser.error(f"--rate must be a positive number of submissions per second, got {args.rate}")

    load_before = os.getloadavg()
    results = []
    sqlite_dir = Path(tempfile.mkdtemp(prefix="r3d-bench-sqlite-db-"))
    results.append(run_one("sqlite", f"sqlite:///{sqlite_dir / 'request3d.db'}", args))
    if args.postgres:
        url, drop = _fresh_postgres(args.postgres)
        try:
            results.append(run_one("postgresql", url, args))
        finally:
            drop()

    cpu = cpu_model()
    mode = f"open loop at {args.rate:g}/s offered" if args.rate else "closed loop"
    print(f"machine: {cpu}, {os.cpu_count()} cores; concurrency {args.concurrency}; {mode}")
    load = os.getloadavg()
    print(f"load average (1 min) before: {load_before[0]:.2f}, after: {load[0]:.2f}")
    header = ["database", "sketches/s", "p50 ms", "p99 ms", "max ms", "server CPU ms", "errors"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in results:
        cells = [
            r["database"],
            f"{r['per_second']:.0f}",
            f"{r['p50_ms']:.1f}",
            f"{r['p99_ms']:.1f}",
            f"{r['max_ms']:.1f}",
            f"{r['server_cpu_ms']:.2f}",
            str(r["errors"]),
        ]
        print("| " + " | ".join(cells) + " |")
    for r in results:
        print(f"{r['database']}: {r['probe_summary']}")
    if args.json:
        args.json.write_text(json.dumps({"machine": cpu, "results": results}, indent=1))


if __name__ == "__main__":
    main()
