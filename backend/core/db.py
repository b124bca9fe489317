"""Database engine and sessions for SQLite (embedded) and PostgreSQL (scaled)."""

from __future__ import annotations

import logging
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from backend.core.errors import ApiError

SQLITE_BUSY_TIMEOUT_MS = 10_000
WAL_CHECKPOINT_INTERVAL_S = 1.0
log = logging.getLogger("request3d.db")


def is_sqlite(url: str) -> bool:
    """True for a SQLite URL."""
    return make_url(url).get_backend_name() == "sqlite"


def _configure_sqlite(dbapi_connection, connection_record) -> None:  # noqa: ANN001
    # WAL lets readers work beside the one writer; synchronous=FULL keeps a committed
    # transaction through power loss (NORMAL can roll it back, see PLATFORM-NOTES).
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=FULL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
    cursor.close()


READ_ONLY = {"request3d_read_only": True}
"""Execution options for a transaction that only reads (``session.connection(
execution_options=READ_ONLY)`` before the first query): on SQLite it begins DEFERRED and so
never waits for, or blocks, the one writer."""


class _SqliteWriterGate:
    """One write transaction at a time per engine inside this process, queued on a lock.

    SQLite allows one writer; a second ``BEGIN IMMEDIATE`` waits in SQLite's busy handler,
    which polls with sleeps of up to 100 ms, so concurrent request threads got tail latencies
    of a second. Queueing them on a lock first hands the write lock over at once; other
    processes (workers) still meet the busy handler. The lock wait is bounded by the busy
    timeout, after which the transaction proceeds without it (SQLite then decides), so a
    thread that opens a second write transaction while holding one gets SQLite's "database is
    locked" as before, never a deadlock.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()

    def begin(self, conn) -> None:  # noqa: ANN001
        # Take the write lock at BEGIN so read-then-write transactions never fail halfway
        # with "database is locked" when another writer got there first.
        if conn.get_execution_options().get("request3d_read_only"):
            conn.exec_driver_sql("BEGIN")
            return
        held = self._lock.acquire(timeout=SQLITE_BUSY_TIMEOUT_MS / 1000)
        conn.info["request3d_writer_gate"] = held
        try:
            conn.exec_driver_sql("BEGIN IMMEDIATE")
        except BaseException:
            self.end(conn)
            raise

    def end(self, conn) -> None:  # noqa: ANN001
        if conn.info.pop("request3d_writer_gate", False):
            self._lock.release()


class TextWithNul(ApiError):
    """Text with a NUL character (U+0000) cannot be stored: PostgreSQL refuses it in any
    text column, so the service refuses it on both databases."""

    status = 400
    code = "nul_character"


def _refuse_nul(conn, cursor, statement, parameters, context, executemany) -> None:  # noqa: ANN001
    # The last line of defence behind the request checks (backend.api.request_checks): any
    # door without one (the CLI, WebSocket fields, a future route) gets the same clean error
    # on both databases instead of psycopg's DataError (a 500) on PostgreSQL only.
    # One row (a tuple or a dict), a list of rows (executemany), or one flattened row of a
    # batch (insertmanyvalues, which reports executemany too).
    rows = parameters if executemany and isinstance(parameters, list) else (parameters,)
    for row in rows:
        if not row:
            continue
        for value in row.values() if isinstance(row, dict) else row:
            if type(value) is str and "\x00" in value:
                raise TextWithNul(
                    "Text may not contain a NUL character (U+0000); remove it and send again."
                )


def make_engine(url: str, *, read_only: bool = False, **kwargs) -> Engine:  # noqa: ANN003
    """Create an engine; SQLite gets WAL, synchronous=FULL, foreign keys and busy_timeout.

    ``read_only=True`` is for code that only reads (a job's subprocess reading its inputs):
    its SQLite transactions begin DEFERRED, so a long read never holds the one write lock.
    """
    if is_sqlite(url):
        database = make_url(url).database
        if database and database != ":memory:":
            Path(database).parent.mkdir(parents=True, exist_ok=True)
        if read_only:
            kwargs["execution_options"] = {**kwargs.get("execution_options", {}), **READ_ONLY}
        engine = create_engine(
            url, connect_args={"check_same_thread": False, "isolation_level": None}, **kwargs
        )
        event.listen(engine, "connect", _configure_sqlite)
        gate = _SqliteWriterGate()
        event.listen(engine, "begin", gate.begin)
        event.listen(engine, "commit", gate.end)
        event.listen(engine, "rollback", gate.end)
    else:
        engine = create_engine(url, pool_pre_ping=True, **kwargs)
    event.listen(engine, "before_cursor_execute", _refuse_nul)
    return engine


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """Session factory; objects stay readable after commit."""
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def transaction(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session whose work is committed on exit and rolled back on error."""
    with factory() as session, session.begin():
        yield session


class WalCheckpointer:
    """Checkpoints a SQLite database's WAL from a background thread, so commits never do.

    By default the commit that takes the WAL past 1000 pages copies them into the database
    file and fsyncs it, 10-30 ms on this project's disks: under a steady write load about one
    commit a second waited that long, and every request queued behind it (the API's p99).
    The server's connections turn that off (``wal_autocheckpoint=0``) and this thread runs
    a PASSIVE checkpoint every ``interval_s`` on its own connection instead: it never waits
    for, or blocks, the writer or readers, and once it has caught up the next write starts
    the WAL over, so the file stays small. Other processes (workers, the CLI) keep SQLite's
    automatic checkpoints. Only for file databases; ``request3d serve`` starts one.
    """

    def __init__(self, engine: Engine, *, interval_s: float = WAL_CHECKPOINT_INTERVAL_S) -> None:
        database = make_url(str(engine.url)).database
        if not is_sqlite(str(engine.url)) or not database or database == ":memory:":
            raise ValueError("WAL checkpoints are for SQLite file databases")
        self._engine = engine
        self._database = database
        self._interval_s = interval_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> WalCheckpointer:
        """Turn off the engine's automatic checkpoints and start checkpointing here."""
        event.listen(self._engine, "connect", _no_autocheckpoint)
        self._engine.dispose()  # connections made before this point get the setting too
        self._thread = threading.Thread(target=self._run, name="wal-checkpoint", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread after a last checkpoint."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)

    def _run(self) -> None:
        conn = sqlite3.connect(self._database, isolation_level=None, check_same_thread=False)
        try:
            conn.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
            while True:
                stopping = self._stop.wait(self._interval_s)
                try:
                    conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
                except sqlite3.Error:  # e.g. the database was removed under us; keep trying
                    log.exception("WAL checkpoint of %s failed", self._database)
                if stopping:
                    return
        finally:
            conn.close()


def _no_autocheckpoint(dbapi_connection, connection_record) -> None:  # noqa: ANN001
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA wal_autocheckpoint=0")
    cursor.close()
