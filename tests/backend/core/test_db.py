"""Database engines: a read-only engine's long read never holds SQLite's write lock."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from sqlalchemy import event, text

from backend.core.db import WalCheckpointer, make_engine


def test_a_long_read_only_transaction_does_not_block_a_writer(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    writer, reader = make_engine(url), make_engine(url, read_only=True)
    try:
        with writer.begin() as conn:
            conn.execute(text("CREATE TABLE t (x INTEGER)"))
        with reader.connect() as conn, conn.begin():
            assert conn.execute(text("SELECT count(*) FROM t")).scalar() == 0
            started = time.monotonic()
            with writer.begin() as other:  # would wait for the busy timeout behind IMMEDIATE
                other.execute(text("INSERT INTO t VALUES (1)"))
            assert time.monotonic() - started < 1.0
            # The reader's snapshot predates the insert.
            assert conn.execute(text("SELECT count(*) FROM t")).scalar() == 0
        with reader.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM t")).scalar() == 1
    finally:
        writer.dispose()
        reader.dispose()


def _wal_bytes_after_commits(tmp_path: Path, name: str, *, checkpointer: bool) -> int:
    url = f"sqlite:///{tmp_path / name}"
    engine = make_engine(url)
    background = WalCheckpointer(engine, interval_s=0.02).start() if checkpointer else None
    if background is None:  # the same connections, but nobody checkpoints
        event.listen(engine, "connect", lambda conn, _: conn.execute("PRAGMA wal_autocheckpoint=0"))
    try:
        with engine.begin() as conn:
            conn.execute(text("CREATE TABLE t (id INTEGER PRIMARY KEY, payload TEXT)"))
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA wal_autocheckpoint").scalar() == 0
        for i in range(400):  # one commit each, as the sketch writer does under light load
            with engine.begin() as conn:
                conn.execute(text("INSERT INTO t (payload) VALUES (:p)"), {"p": "x" * 3000})
            if i % 50 == 0:
                time.sleep(0.05)  # let the checkpointer (if any) catch up now and then
        with engine.connect() as conn:
            assert conn.exec_driver_sql("SELECT count(*) FROM t").scalar() == 400
        # Measured before the last connection closes (SQLite then folds the WAL in).
        return (tmp_path / f"{name}-wal").stat().st_size
    finally:
        if background is not None:
            background.stop()
        engine.dispose()


def test_the_servers_checkpointer_keeps_the_wal_small_without_commits_checkpointing(
    tmp_path: Path,
) -> None:
    # Commits never checkpoint (wal_autocheckpoint=0) in both runs; only the background
    # thread does, and with it the WAL starts over instead of holding every commit.
    unchecked = _wal_bytes_after_commits(tmp_path, "unchecked.db", checkpointer=False)
    checked = _wal_bytes_after_commits(tmp_path, "checked.db", checkpointer=True)
    assert unchecked > 400 * 3000  # every row is still in the WAL
    assert checked < unchecked / 3, (checked, unchecked)


def test_the_checkpointer_refuses_what_has_no_wal() -> None:
    with pytest.raises(ValueError, match="SQLite file"):
        WalCheckpointer(make_engine("sqlite://"))
