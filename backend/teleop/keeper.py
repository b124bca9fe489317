"""Teleop journals kept outside the host: an episode in progress survives its server.

The web process's :class:`~backend.teleop.journal.EpisodeJournal` of each session lets it
store the episode of an arena process that died. A host that dies outright takes that
memory with it, so each web process also writes its journals to the shared database
(``teleop_journals``): every ``teleop_journal_seconds`` it upserts the episodes whose steps
changed, deletes the ones its arenas have stored, and touches every row it owns (its
heartbeat). Every few seconds it also looks for rows nobody has touched for
``teleop_journal_stale_seconds``: their server stopped. It claims each (``SKIP LOCKED`` on
PostgreSQL, so servers never take the same one), rebuilds the episode with ``sim.replay``,
stores it flagged incomplete (or names the demonstration its arena stored before it died:
an arena told to stop stores its episodes itself) and keeps the row with the outcome. The
contractor's next teleop session, on any server, reads those rows out in its ``hello``
(``recovered``) and deletes them.

Cost: about ``5 x steps`` bytes per episode in progress per write (its keys and input
seqs), one transaction a second per server; nothing in the frame path.
"""

from __future__ import annotations

import asyncio
import logging
import uuid
from array import array
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import and_, bindparam, delete, or_, select, update
from sqlalchemy.orm import Session, sessionmaker

from backend.core.db import READ_ONLY, transaction
from backend.jobs.queue import db_later, db_now
from backend.tables import TeleopJournal
from backend.teleop.journal import EpisodeJournal, JournalEpisode, salvage

log = logging.getLogger("request3d.teleop")

RECOVERING = "recovering"  # outcome of a row a server has claimed and is storing
DONE = ("stored", "failed")  # outcomes the contractor is told of
RECOVERED_KEEP_DAYS = 30  # a recovered episode nobody came back for is forgotten after this


@dataclass(frozen=True)
class JournalRow:
    """One episode in progress as written: a snapshot taken on the event loop's thread."""

    key: str
    user_id: int
    variant: str
    episode: JournalEpisode
    steps: int
    keys: bytes
    seqs: bytes

    @classmethod
    def of(cls, key: str, journal: EpisodeJournal, episode: JournalEpisode) -> JournalRow:
        steps = episode.steps  # the arrays only grow; read both up to the same step
        seqs = np.frombuffer(episode.seqs, dtype=np.uint32, count=steps)
        return cls(
            key=key,
            user_id=journal.user_id,
            variant=journal.variant,
            episode=episode,
            steps=steps,
            keys=episode.keys[:steps].tobytes(),
            seqs=seqs.astype("<u4", copy=False).tobytes(),
        )

    def values(self) -> dict[str, Any]:
        """The row's columns."""
        e = self.episode
        return {
            "user_id": self.user_id,
            "variant": self.variant,
            "episode": e.number,
            "seed": e.seed,
            "controller_seed": e.controller_seed,
            **self.progress(),
        }

    def progress(self) -> dict[str, Any]:
        """The columns that change as the episode goes on."""
        e = self.episode
        return {
            "steps": self.steps,
            "keys": self.keys,
            "seqs": self.seqs,
            "apples": e.apples,
            "violations": e.violations,
        }


def episode_of(row: TeleopJournal) -> JournalEpisode:
    """The journal episode a row holds."""
    return JournalEpisode(
        number=row.episode,
        seed=row.seed,
        controller_seed=row.controller_seed,
        keys=array("B", row.keys),
        seqs=array("I", np.frombuffer(row.seqs, dtype="<u4").astype(np.uint32).tobytes()),
        apples=row.apples,
        violations=row.violations,
    )


class JournalWriter:
    """Writes one server's journals (blocking: call it off the event loop)."""

    def __init__(self, sessions: sessionmaker[Session], server_id: str) -> None:
        self.sessions = sessions
        self.server_id = server_id
        self.written: dict[str, int] = {}  # key -> steps as last written

    def write(self, rows: Iterable[JournalRow]) -> None:
        """Make the table hold exactly ``rows`` for this server, and touch them all: a
        delete of the episodes gone, an insert of the new ones, one executemany update of
        those whose steps changed and one heartbeat update, in one transaction (SQLAlchemy
        Core: the ORM's per-statement work was most of the cost, docs/benchmarks.md)."""
        rows = {row.key: row for row in rows}
        if not rows and not self.written:
            return  # nothing to write or delete: an idle server does not write at all
        table = TeleopJournal.__table__
        key = table.c.episode_key
        with transaction(self.sessions) as db:
            conn = db.connection()
            gone = [k for k in self.written if k not in rows]
            if gone:
                conn.execute(table.delete().where(key.in_(gone), table.c.outcome.is_(None)))
            new = [k for k in rows if k not in self.written]
            if new:
                # A row an unanswered commit did write is replaced, not doubled.
                conn.execute(table.delete().where(key.in_(new)))
                conn.execute(
                    table.insert(),
                    [
                        {"episode_key": k, "server_id": self.server_id, **rows[k].values()}
                        for k in new
                    ],
                )
            changed = [
                {"b_key": k, **row.progress()}
                for k, row in rows.items()
                if k in self.written and self.written[k] != row.steps
            ]
            if changed:
                conn.execute(table.update().where(key == bindparam("b_key")), changed)
            conn.execute(
                table.update()
                .where(table.c.server_id == self.server_id, table.c.outcome.is_(None))
                .values(updated_at=db_now(db))
            )
        self.written = {k: row.steps for k, row in rows.items()}


def recover_one(sessions: sessionmaker[Session], store: Any, stale_s: float) -> str | None:
    """Claim one stale row, store its episode and record the outcome; its key, or None when
    there is none. The claim (``outcome`` "recovering", touched now) is its own short
    transaction (``SKIP LOCKED`` on PostgreSQL: another server takes the next row); a server
    that dies while recovering leaves a row that goes stale again and is claimed anew."""
    with transaction(sessions) as db:
        candidate = (
            select(TeleopJournal.episode_key)
            .where(
                or_(TeleopJournal.outcome.is_(None), TeleopJournal.outcome == RECOVERING),
                TeleopJournal.updated_at < db_later(db, -stale_s),
            )
            .order_by(TeleopJournal.updated_at)
            .limit(1)
        )
        if db.get_bind().dialect.name == "postgresql":
            candidate = candidate.with_for_update(skip_locked=True)
        claimed = db.execute(
            update(TeleopJournal)
            .where(TeleopJournal.episode_key == candidate.scalar_subquery())
            .values(outcome=RECOVERING, updated_at=db_now(db))
            .returning(TeleopJournal.episode_key)
            .execution_options(synchronize_session=False)
        ).scalar()
        if claimed is None:
            return None
        row = db.get(TeleopJournal, claimed)
        assert row is not None
        variant, user_id, episode = row.variant, row.user_id, episode_of(row)
    message = salvage(
        sessions,
        store,
        variant=variant,
        user_id=user_id,
        episode=episode,
        reason="server_failed",
    )
    outcome = "stored" if message.get("stored") else "failed"
    with transaction(sessions) as db:
        db.execute(
            update(TeleopJournal)
            .where(TeleopJournal.episode_key == claimed)
            .values(
                outcome=outcome,
                demonstration_id=message.get("demonstration_id"),
                error=message.get("error"),
                updated_at=db_now(db),
            )
        )
    log.warning(
        "teleop: episode %s of a server that stopped (%d steps): %s",
        claimed,
        episode.steps,
        outcome,
    )
    return claimed


def recover_stale(sessions: sessionmaker[Session], store: Any, stale_s: float) -> int:
    """Recover every stale row; forget recovered ones nobody came back for. How many. Reads
    first: with nothing to do, it writes nothing (no write transaction on an idle server)."""
    with sessions() as db:
        db.connection(execution_options=READ_ONLY)  # a read: SQLite's lock is not taken
        due = db.scalars(
            select(TeleopJournal.episode_key)
            .where(
                or_(
                    and_(
                        or_(TeleopJournal.outcome.is_(None), TeleopJournal.outcome == RECOVERING),
                        TeleopJournal.updated_at < db_later(db, -stale_s),
                    ),
                    and_(
                        TeleopJournal.outcome.in_(DONE),
                        TeleopJournal.updated_at < db_later(db, -RECOVERED_KEEP_DAYS * 86400.0),
                    ),
                )
            )
            .limit(1)
        ).first()
    if due is None:
        return 0
    count = 0
    while recover_one(sessions, store, stale_s) is not None:
        count += 1
    with transaction(sessions) as db:
        db.execute(
            delete(TeleopJournal).where(
                TeleopJournal.outcome.in_(DONE),
                TeleopJournal.updated_at < db_later(db, -RECOVERED_KEEP_DAYS * 86400.0),
            )
        )
    return count


def take_recovered(db: Session, user_id: int) -> list[dict[str, Any]]:
    """The contractor's episodes recovered from servers that stopped, for the ``hello``;
    deleted as they are read (each is told once)."""
    rows = db.scalars(
        select(TeleopJournal)
        .where(TeleopJournal.user_id == user_id, TeleopJournal.outcome.in_(DONE))
        .order_by(TeleopJournal.started_at)
    ).all()
    out = [
        {
            "variant": row.variant,
            "steps": row.steps,
            "apples": row.apples,
            "violations": row.violations,
            "seed": row.seed,
            "stored": row.outcome == "stored",
            "demonstration_id": row.demonstration_id,
            "error": row.error,
        }
        for row in rows
    ]
    for row in rows:
        db.delete(row)
    return out


class JournalKeeper:
    """The web process's loop: write the hub's journals, recover stale ones."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        store: Any,
        journals: Callable[[], list[tuple[int, EpisodeJournal]]],
        *,
        write_s: float,
        stale_s: float,
        server_id: str | None = None,
    ) -> None:
        self.sessions = sessions
        self.store = store
        self.journals = journals
        self.write_s = write_s
        self.stale_s = stale_s
        self.server_id = server_id or uuid.uuid4().hex[:16]
        self.writer = JournalWriter(sessions, self.server_id)
        self.recover_every = max(1, round(min(10.0, stale_s / 3) / write_s))

    def snapshot(self) -> list[JournalRow]:
        """The rows to write, read on the event loop's thread (the journals live there)."""
        return [
            JournalRow.of(f"{self.server_id}:{sid}:{episode.number}", journal, episode)
            for sid, journal in self.journals()
            for episode in journal.pending()
        ]

    async def run(self) -> None:
        tick = 0
        while True:
            try:
                await asyncio.to_thread(self.writer.write, self.snapshot())
                if tick % self.recover_every == 0:
                    await asyncio.to_thread(recover_stale, self.sessions, self.store, self.stale_s)
            except asyncio.CancelledError:
                raise
            except Exception:  # noqa: BLE001 - the database may be back next time
                log.exception("teleop: writing or recovering the journals failed")
            tick += 1
            await asyncio.sleep(self.write_s)


def start_journal_keeper(state: Any) -> asyncio.Task[None] | None:
    """Start the app's keeper on the running loop (None when ``teleop_journal_seconds`` is
    0); its journals are the app's teleop hub's, made on first use."""
    settings = state.settings
    if not settings.teleop_journal_seconds:
        return None

    def journals() -> list[tuple[int, EpisodeJournal]]:
        hub = getattr(state, "teleop_hub", None)
        return hub.journals() if hub is not None else []

    keeper = state.journal_keeper = JournalKeeper(
        state.sessionmaker,
        state.artifacts,
        journals,
        write_s=settings.teleop_journal_seconds,
        stale_s=settings.teleop_journal_stale_seconds,
    )
    return asyncio.get_running_loop().create_task(keeper.run(), name="teleop-journal-keeper")
