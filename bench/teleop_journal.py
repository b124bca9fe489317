"""What keeping teleop journals in the database costs a server (backend/teleop/keeper.py).

N sessions record in real time (60 steps a second each, fed to their journals as the hub
feeds them); every ``--interval`` seconds the keeper's writer writes them all, as the
server's keeper does. Reported per N: the time of one write (the blocking call the keeper
runs in a thread: upserts, heartbeat, commit), its CPU, and the bytes of journal per
session. Usage::

    .venv/bin/python bench/teleop_journal.py --sessions 10,50,200 \
        [--database-url postgresql+psycopg://postgres@127.0.0.1:5432/test]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common import cpu_model  # noqa: E402  (bench/common.py)

from backend.accounts import create_user  # noqa: E402
from backend.core.db import make_engine, make_sessionmaker, transaction  # noqa: E402
from backend.migrate import upgrade  # noqa: E402
from backend.tables import Role, TeleopJournal  # noqa: E402
from backend.teleop.journal import EpisodeJournal  # noqa: E402
from backend.teleop.keeper import JournalKeeper  # noqa: E402
from backend.teleop.protocol import FLAG_EPISODE_START, pack_header  # noqa: E402


def frame(step: int, seq: int, flags: int = 0) -> bytes:
    return pack_header(flags=flags, episode=1, step=step, last_seq=seq, apples=0, violations=0)


def run(url: str, sessions: int, writes: int, interval: float) -> dict[str, float]:
    upgrade(url)
    engine = make_engine(url)
    maker = make_sessionmaker(engine)
    with transaction(maker) as db:
        db.query(TeleopJournal).delete()
        user = create_user(
            db, username=f"bench-{time.monotonic_ns()}", role=Role.contractor, password="x" * 12
        )
        user_id = user.id
    journals = []
    for sid in range(sessions):
        journal = EpisodeJournal(variant="cliff-small", user_id=user_id)
        journal.started(1, 1000 + sid, 2000 + sid)
        journal.frame(frame(0, 0, FLAG_EPISODE_START))
        journals.append((sid, journal))
    keeper = JournalKeeper(maker, None, lambda: journals, write_s=interval, stale_s=30.0)
    step = 0
    walls, cpus, snaps = [], [], []
    for _ in range(writes):
        for _ in range(round(60 * interval)):  # a second of play at 60 Hz
            step += 1
            for _, journal in journals:
                journal.input(step, 1)
                journal.frame(frame(step, step))
        snap = time.process_time()
        rows = keeper.snapshot()  # on the event loop's thread, in the server
        snaps.append(time.process_time() - snap)
        wall, cpu = time.perf_counter(), time.process_time()
        keeper.writer.write(rows)
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    with transaction(maker) as db:
        db.query(TeleopJournal).delete()
    engine.dispose()
    return {
        "sessions": sessions,
        "steps": step,
        "write_ms_median": 1000 * statistics.median(walls),
        "write_ms_max": 1000 * max(walls),
        "cpu_ms_median": 1000 * statistics.median(cpus),
        "snapshot_ms_median": 1000 * statistics.median(snaps),
        "cpu_share_of_a_core": (statistics.median(cpus) + statistics.median(snaps)) / interval,
        "bytes_per_session": 5 * step,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sessions", default="10,50,200")
    parser.add_argument("--writes", type=int, default=15, help="writes per N (15 s of play)")
    parser.add_argument("--interval", type=float, default=1.0)
    parser.add_argument("--database-url", default=None, help="default: a SQLite file")
    a = parser.parse_args()
    url = a.database_url or f"sqlite:///{tempfile.mkdtemp()}/bench.db"
    print(f"# {cpu_model()}; {url.split('://')[0]}; a write every {a.interval:g} s")
    print(
        "| sessions | steps each | write ms (median, max) | CPU ms a write"
        " | snapshot ms (event loop) | share of a core |"
    )
    print("|---:|---:|---:|---:|---:|---:|")
    for n in (int(x) for x in a.sessions.split(",")):
        r = run(url, n, a.writes, a.interval)
        print(
            f"| {n} | {r['steps']} | {r['write_ms_median']:.1f}, {r['write_ms_max']:.1f} | "
            f"{r['cpu_ms_median']:.1f} | {r['snapshot_ms_median']:.2f} | "
            f"{100 * r['cpu_share_of_a_core']:.2f}% |",
            flush=True,
        )
        print(json.dumps(r), file=sys.stderr)


if __name__ == "__main__":
    main()
