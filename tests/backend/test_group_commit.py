"""The sketch writer's batches: rejected sketches leave the rest, a database refusal too."""

from __future__ import annotations

import asyncio
import math
import threading
import time
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import func, insert, select
from support.api import Api

from backend.core.db import make_engine
from backend.core.errors import ApiError
from backend.group_commit import SketchGroupCommit, SketchSubmission, _Item
from backend.tables import AuditEntry, Sketch, SketchAssignment

VALUES = [round(math.cos(i / 7), 4) for i in range(50)]


def _leases(api: Api, clips: int) -> tuple[int, list[int], list[SketchAssignment]]:
    """Ann, ``clips`` clips and a live lease of hers on each (the queue hands out one at a
    time; the writer does not care how they were leased). The table allows one open lease
    per contractor, so all but the first are marked released: the writer reads only expiry
    and completion."""
    clip_ids = api.clips(clips)
    ann = api.user("ann", "contractor")
    now = datetime.now(UTC)
    with api.db() as session:
        leases = [
            SketchAssignment(
                clip_id=clip_id,
                contractor_id=ann.id,
                expires_at=now + timedelta(minutes=10),
                released_at=now if i else None,
            )
            for i, clip_id in enumerate(clip_ids)
        ]
        session.add_all(leases)
    return ann.id, clip_ids, leases


def _batch(loop: asyncio.AbstractEventLoop, submissions: list[SketchSubmission]) -> list[_Item]:
    return [_Item(s, f"req-{i}", loop, loop.create_future()) for i, s in enumerate(submissions)]


def _outcomes(loop: asyncio.AbstractEventLoop, batch: list[_Item]) -> list[object]:
    async def collect() -> list[object]:
        return await asyncio.gather(*(item.future for item in batch), return_exceptions=True)

    return loop.run_until_complete(asyncio.wait_for(collect(), 30))


def _count(api: Api) -> int:
    with api.db() as session:
        return session.scalar(select(func.count()).select_from(Sketch))


def test_a_batch_keeps_good_sketches_beside_rejected_ones(api: Api) -> None:
    ann_id, (a, b, c), _ = _leases(api, 3)
    writer = SketchGroupCommit(api.app.state.sessionmaker)
    loop = asyncio.new_event_loop()
    try:
        batch = _batch(
            loop,
            [
                SketchSubmission(ann_id, a, VALUES, 1.0, "a"),
                SketchSubmission(ann_id, b, VALUES[:10], 1.0, "b"),  # wrong length
                SketchSubmission(ann_id, c, VALUES, 1.0, "c"),
                SketchSubmission(ann_id, a, VALUES, 1.0, "a"),  # a retry within the batch
                SketchSubmission(ann_id, 99_999, VALUES, 1.0, "d"),  # no such clip
            ],
        )
        assert writer._commit(batch) == []
        first, wrong, third, retry, missing = _outcomes(loop, batch)
    finally:
        loop.close()
    assert first[1] is True and third[1] is True
    assert retry[0].id == first[0].id and retry[1] is False
    assert isinstance(wrong, ApiError) and wrong.code == "invalid_sketch"
    assert isinstance(missing, ApiError) and missing.status == 404
    assert _count(api) == 2


def test_a_batch_that_loses_a_race_redoes_the_rest_with_savepoints(
    api: Api, database_url: str
) -> None:
    # Another process holds an uncommitted sketch with the key the batch's first item uses.
    # PostgreSQL: the batch's insert waits on the unique index and then fails, so the batch
    # is done again with a savepoint per sketch. SQLite: the batch waits for the write lock
    # and then sees the row. Either way: the raced sketch is answered as the stored one, the
    # other sketch of the batch is written, and nothing is stored twice.
    ann_id, (a, b), leases = _leases(api, 2)
    writer = SketchGroupCommit(api.app.state.sessionmaker)
    loop = asyncio.new_event_loop()
    other_process = make_engine(database_url)
    try:
        batch = _batch(
            loop,
            [
                SketchSubmission(ann_id, a, VALUES, 2.0, "raced"),
                SketchSubmission(ann_id, b, VALUES, 2.0, "plain"),
            ],
        )
        with other_process.connect() as conn:
            transaction = conn.begin()
            conn.execute(
                insert(Sketch.__table__).values(
                    clip_id=a,
                    contractor_id=ann_id,
                    assignment_id=leases[0].id,
                    values=VALUES,
                    time_spent_s=2.0,
                    idempotency_key="raced",
                    created_at=datetime.now(UTC),
                )
            )
            retry: list[_Item] = []
            worker = threading.Thread(target=lambda: retry.extend(writer._commit(batch)))
            worker.start()
            time.sleep(0.5)
            assert worker.is_alive()  # waiting on the other transaction
            transaction.commit()
            worker.join(timeout=60)
        assert retry == []
        raced, plain = _outcomes(loop, batch)
    finally:
        loop.close()
        other_process.dispose()
    assert raced[1] is False and raced[0].idempotency_key == "raced"
    assert plain[1] is True and plain[0].clip_id == b
    assert _count(api) == 2


def test_one_batch_of_several_contractors_is_checked_as_if_one_by_one(api: Api) -> None:
    # The batch is checked with one query per step for everyone in it: another contractor's
    # lease, key or earlier sketch of the same batch must not leak into a submission's checks.
    ann_id, (a, b), _ = _leases(api, 2)
    bob = api.user("bob", "contractor")
    with api.db() as session:
        session.add(
            SketchAssignment(
                clip_id=b,
                contractor_id=bob.id,
                expires_at=datetime.now(UTC) + timedelta(minutes=10),
            )
        )
    writer = SketchGroupCommit(api.app.state.sessionmaker)
    loop = asyncio.new_event_loop()
    try:
        batch = _batch(
            loop,
            [
                SketchSubmission(ann_id, a, VALUES, 1.0, "k1"),
                SketchSubmission(bob.id, b, VALUES, 1.0, "k1"),  # same key, another person
                SketchSubmission(bob.id, a, VALUES, 1.0, "k2"),  # Ann's lease, not his
                SketchSubmission(ann_id, a, VALUES, 1.0, "k3"),  # her lease, used above
                SketchSubmission(ann_id, b, VALUES, 1.0, "k1"),  # her key, another clip
            ],
        )
        assert writer._commit(batch) == []
        ann_a, bob_b, bob_a, again, reused = _outcomes(loop, batch)
        later = _batch(loop, [SketchSubmission(ann_id, a, VALUES, 1.0, "k1")])
        assert writer._commit(later) == []
        (retry,) = _outcomes(loop, later)
    finally:
        loop.close()
    assert ann_a[1] is True and (ann_a[0].contractor_id, ann_a[0].clip_id) == (ann_id, a)
    assert bob_b[1] is True and (bob_b[0].contractor_id, bob_b[0].clip_id) == (bob.id, b)
    assert isinstance(bob_a, ApiError) and bob_a.code == "no_lease"
    assert isinstance(again, ApiError) and again.code == "already_sketched"
    assert isinstance(reused, ApiError) and reused.code == "idempotency_key_reused"
    assert retry[1] is False and retry[0].id == ann_a[0].id
    assert _count(api) == 2
    with api.db() as session:
        audit = session.execute(
            select(AuditEntry.target, AuditEntry.request_id, AuditEntry.user_id).where(
                AuditEntry.action == "sketch.create"
            )
        ).all()
    # One entry per stored sketch, each with its own request's id.
    assert sorted(audit) == sorted(
        [(f"sketch:{ann_a[0].id}", "req-0", ann_id), (f"sketch:{bob_b[0].id}", "req-1", bob.id)]
    )


def test_the_apps_lifespan_closes_the_sketch_writer(sqlite_api: Api) -> None:
    _, (clip_id,), _ = _leases(sqlite_api, 1)
    writer = sqlite_api.app.state.sketch_writer
    with sqlite_api.login("ann") as ann:  # the server starts, and stops at the end
        r = ann.post(
            f"/api/v1/clips/{clip_id}/sketches",
            json={"values": VALUES, "time_spent_s": 1.0},
            headers={"Idempotency-Key": "k"},
        )
        assert r.status_code == 201, r.text
        assert writer._thread is not None and writer._thread.is_alive()
    assert not writer._thread.is_alive()
    with pytest.raises(RuntimeError, match="shut down"):
        writer._enqueue([])
