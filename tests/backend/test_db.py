"""Database engines: a read-only engine's long read never holds SQLite's write lock."""

from __future__ import annotations

import time
from pathlib import Path

from sqlalchemy import text

from backend.core.db import make_engine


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
