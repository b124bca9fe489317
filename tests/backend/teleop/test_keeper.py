"""backend.teleop.keeper: journals written to the database, and stale ones recovered."""

from __future__ import annotations

import threading
from datetime import UTC, datetime, timedelta

import numpy as np
from sqlalchemy import select, update
from support.api import Api
from support.journals import VARIANT, frame_message, played

from backend.tables import Demonstration, TeleopJournal
from backend.teleop.journal import EpisodeJournal
from backend.teleop.keeper import (
    JournalKeeper,
    JournalRow,
    JournalWriter,
    episode_of,
    recover_stale,
    take_recovered,
)


def _rows(api: Api) -> dict[str, TeleopJournal]:
    with api.db() as session:
        rows = session.scalars(select(TeleopJournal)).all()
        session.expunge_all()
    return {row.episode_key: row for row in rows}


def _keeper(api: Api, journals: list[tuple[int, EpisodeJournal]], **kw) -> JournalKeeper:
    return JournalKeeper(
        api.app.state.sessionmaker,
        api.store,
        lambda: journals,
        write_s=kw.pop("write_s", 1.0),
        stale_s=kw.pop("stale_s", 30.0),
        **kw,
    )


def test_the_writer_keeps_one_row_per_episode_not_yet_stored(api: Api) -> None:
    cora = api.user("cora", "contractor").id
    journal, _ = played([0b0001] * 10)
    journal.user_id = cora
    keeper = _keeper(api, [(7, journal)], server_id="host-a")
    keeper.writer.write(keeper.snapshot())
    (row,) = _rows(api).values()
    assert (row.episode_key, row.server_id, row.user_id, row.variant) == (
        "host-a:7:1",
        "host-a",
        cora,
        VARIANT,
    )
    assert (row.seed, row.controller_seed, row.steps, row.outcome) == (11, 5, 10, None)
    # What it holds rebuilds the journal's episode exactly.
    episode = journal.in_progress()
    assert episode is not None
    stored = episode_of(row)
    assert (stored.keys, stored.seqs) == (episode.keys, episode.seqs)
    first_touch = row.updated_at
    # A writer that does not know the row is there (its commit's answer was lost) replaces it.
    JournalWriter(api.app.state.sessionmaker, "host-a").write(keeper.snapshot())
    assert list(_rows(api)) == ["host-a:7:1"]

    # More steps: the row follows; the heartbeat moves on.
    journal.input(200, 0b0011)
    for step in range(11, 16):
        journal.frame(frame_message(step, 200))
    keeper.writer.write(keeper.snapshot())
    (row,) = _rows(api).values()
    assert row.steps == 15 and list(row.keys[10:]) == [0b0011] * 5
    assert row.updated_at >= first_touch

    # The arena said it stored it: the row goes.
    journal.text('{"type": "episode_end", "episode": 1, "stored": true}')
    keeper.writer.write(keeper.snapshot())
    assert _rows(api) == {}


def _dead_server_row(
    api: Api, keys: list[int], user_id: int, seed: int = 11, session: int = 1
) -> JournalRow:
    """A journal written by a server that then stopped (nothing touches it again)."""
    journal, _ = played(keys, seed=seed, user_id=user_id)
    writer = JournalWriter(api.app.state.sessionmaker, "dead-host")
    episode = journal.in_progress()
    assert episode is not None
    row = JournalRow.of(f"dead-host:{session}:{seed}", journal, episode)
    writer.write([row])
    with api.db() as db:  # its server stopped an hour ago
        db.execute(
            update(TeleopJournal)
            .where(TeleopJournal.server_id == "dead-host", TeleopJournal.outcome.is_(None))
            .values(updated_at=datetime.now(UTC) - timedelta(hours=1))
        )
    return row


def test_a_stale_journal_is_stored_incomplete_and_the_contractor_told_once(api: Api) -> None:
    cora = api.user("cora", "contractor").id
    _dead_server_row(api, [0b0001] * 20 + [0b1001] * 20, cora)
    sessions = api.app.state.sessionmaker
    # Not stale yet for a longer timeout: a live server's rows are left alone.
    assert recover_stale(sessions, api.store, stale_s=7200.0) == 0
    assert _rows(api)["dead-host:1:11"].outcome is None
    assert recover_stale(sessions, api.store, stale_s=30.0) == 1
    (row,) = _rows(api).values()
    assert row.outcome == "stored" and row.error is None
    with api.db() as session:
        demo = session.get(Demonstration, row.demonstration_id)
        assert (demo.contractor_id, demo.seed, demo.length, demo.incomplete) == (cora, 11, 40, True)
        frames = api.store.load_frames(demo.frames_artifact)
    _, replay = played([0b0001] * 20 + [0b1001] * 20)
    np.testing.assert_array_equal(frames, replay.frames)
    # Nothing is recovered twice; the contractor is told once, then the row is gone.
    assert recover_stale(sessions, api.store, stale_s=30.0) == 0
    with api.db() as session:
        assert take_recovered(session, api.user("dora", "contractor").id) == []
        (told,) = take_recovered(session, cora)
    assert told == {
        "variant": VARIANT,
        "steps": 40,
        "apples": 0,
        "violations": 0,
        "seed": 11,
        "stored": True,
        "demonstration_id": demo.id,
        "error": None,
    }
    with api.db() as session:
        assert take_recovered(session, cora) == []
    assert _rows(api) == {}


def test_an_episode_its_arena_stored_is_named_not_stored_again(api: Api) -> None:
    """The web process died, its arenas (SIGTERM) stored their episodes, the rows stayed."""
    cora = api.user("cora", "contractor").id
    _dead_server_row(api, [0b0001] * 15, cora)
    sessions = api.app.state.sessionmaker
    assert recover_stale(sessions, api.store, stale_s=30.0) == 1
    (first,) = _rows(api).values()
    _dead_server_row(api, [0b0001] * 15, cora, session=2)  # the same episode, again
    assert recover_stale(sessions, api.store, stale_s=30.0) == 1
    with api.db() as session:
        assert session.query(Demonstration).count() == 1
        told = take_recovered(session, cora)
    assert [t["demonstration_id"] for t in told] == [first.demonstration_id] * 2


def test_a_journal_that_does_not_replay_is_reported_not_stored(api: Api) -> None:
    cora = api.user("cora", "contractor").id
    _dead_server_row(api, [0b0001] * 10, cora)
    with api.db() as session:
        session.execute(update(TeleopJournal).values(apples=2))  # not what the replay gives
    assert recover_stale(api.app.state.sessionmaker, api.store, stale_s=30.0) == 1
    with api.db() as session:
        assert session.query(Demonstration).count() == 0
        (told,) = take_recovered(session, cora)
    assert told["stored"] is False and "the contractor saw" in told["error"]


def test_servers_racing_for_stale_journals_store_each_once(api: Api) -> None:
    cora = api.user("cora", "contractor").id
    for seed in range(20, 28):
        _dead_server_row(api, [0b0001] * 8, cora, seed=seed)
    sessions = api.app.state.sessionmaker
    counts: list[int] = []
    racers = [
        threading.Thread(target=lambda: counts.append(recover_stale(sessions, api.store, 30.0)))
        for _ in range(3)
    ]
    for racer in racers:
        racer.start()
    for racer in racers:
        racer.join()
    assert sum(counts) == 8
    with api.db() as session:
        seeds = session.scalars(select(Demonstration.seed).order_by(Demonstration.seed)).all()
    assert seeds == list(range(20, 28))


def test_an_idle_server_writes_nothing(api: Api) -> None:
    """No session and no stale row: the keeper's write and its sweep send no write at all
    (on SQLite every write transaction takes the database's lock)."""
    from sqlalchemy import event

    statements: list[str] = []

    def record(conn, cursor, statement, *args) -> None:  # noqa: ANN001
        statements.append(" ".join(statement.split()[:2]).upper())

    engine = api.app.state.engine
    event.listen(engine, "before_cursor_execute", record)
    try:
        keeper = _keeper(api, [])
        keeper.writer.write(keeper.snapshot())
        assert recover_stale(api.app.state.sessionmaker, api.store, 30.0) == 0
    finally:
        event.remove(engine, "before_cursor_execute", record)
    # Reads only (SQLite's deferred BEGIN of a read takes no lock; a write's is IMMEDIATE).
    assert statements and all(s.startswith("SELECT") or s == "BEGIN" for s in statements), (
        statements
    )
