"""The sketch queue, sketch submission (validation, idempotency, leases) and clip media."""

from __future__ import annotations

import io
import math
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta

import av
import numpy as np
import pytest
from PIL import Image
from sqlalchemy import func, insert, select, update
from support.api import Api, assert_error

from backend.core.db import make_engine
from backend.tables import AuditEntry, Sketch, SketchAssignment

VALUES = [round(math.sin(i / 8), 4) for i in range(50)]


def _sketch_count(api: Api) -> int:
    with api.db() as session:
        return session.scalar(select(func.count()).select_from(Sketch))


def _submit(client, clip_id: int, values=None, key: str = "k1", **extra):  # noqa: ANN001, ANN202
    body = {"values": VALUES if values is None else values, "time_spent_s": 42.5, **extra}
    return client.post(
        f"/api/v1/clips/{clip_id}/sketches", json=body, headers={"Idempotency-Key": key}
    )


def test_queue_leases_clips_once_per_contractor(api: Api) -> None:
    clip_ids = api.clips(3, wanted=2)
    ann = api.login("ann", "contractor")
    bob = api.login("bob", "contractor")

    first = ann.get("/api/v1/sketch-queue/next")
    assert first.status_code == 200, first.text
    lease = first.json()
    assert lease["clip_id"] == clip_ids[0]
    expires = datetime.fromisoformat(lease["expires_at"])
    assert timedelta(minutes=9) < expires - datetime.now(UTC) <= timedelta(minutes=10)
    assert lease["clip"]["provenance"] is None  # hidden from contractors
    assert lease["clip"]["sprite"] == {
        "url": f"/api/v1/clips/{clip_ids[0]}/sprite",
        "frames": 50,
        "columns": 10,
        "rows": 5,
        "frame_width": 96,
        "frame_height": 72,
    }
    # Asking again while holding a live lease returns the same lease.
    assert ann.get("/api/v1/sketch-queue/next").json()["id"] == lease["id"]
    # Two sketches wanted per clip: bob gets the same clip as ann.
    assert bob.get("/api/v1/sketch-queue/next").json()["clip_id"] == clip_ids[0]

    assert _submit(ann, clip_ids[0]).status_code == 201
    # After sketching, ann moves on and never gets clip 0 again.
    seen = [clip_ids[0]]
    for key in ("k2", "k3"):
        nxt = ann.get("/api/v1/sketch-queue/next").json()
        assert nxt["clip_id"] not in seen
        seen.append(nxt["clip_id"])
        assert _submit(ann, nxt["clip_id"], key=key).status_code == 201
    assert sorted(seen) == clip_ids
    empty = ann.get("/api/v1/sketch-queue/next")
    assert empty.status_code == 204 and empty.content == b""


def test_sketches_per_clip_is_respected(api: Api) -> None:
    (clip_id,) = api.clips(1)  # the setting's default: one sketch per clip
    ann = api.login("ann", "contractor")
    bob = api.login("bob", "contractor")
    assert ann.get("/api/v1/sketch-queue/next").json()["clip_id"] == clip_id
    # The only slot is leased by ann.
    assert bob.get("/api/v1/sketch-queue/next").status_code == 204
    # When ann's lease expires unsketched, the slot frees up for bob (never again for ann).
    with api.db() as session:
        session.execute(
            update(SketchAssignment).values(expires_at=datetime.now(UTC) - timedelta(seconds=1))
        )
    assert bob.get("/api/v1/sketch-queue/next").json()["clip_id"] == clip_id
    assert ann.get("/api/v1/sketch-queue/next").status_code == 204


def test_leases_renew_and_expire(api: Api) -> None:
    (clip_id,) = api.clips(1)
    ann = api.login("ann", "contractor")
    bob = api.login("bob", "contractor")
    lease = ann.get("/api/v1/sketch-queue/next").json()
    with api.db() as session:
        session.execute(
            update(SketchAssignment).values(expires_at=datetime.now(UTC) + timedelta(seconds=5))
        )
    renewed = ann.post(f"/api/v1/sketch-queue/{lease['id']}/renew")
    assert renewed.status_code == 200, renewed.text
    left = datetime.fromisoformat(renewed.json()["expires_at"]) - datetime.now(UTC)
    assert left > timedelta(minutes=9)
    assert_error(bob.post(f"/api/v1/sketch-queue/{lease['id']}/renew"), 404)
    with api.db() as session:
        session.execute(
            update(SketchAssignment).values(expires_at=datetime.now(UTC) - timedelta(seconds=1))
        )
    assert_error(ann.post(f"/api/v1/sketch-queue/{lease['id']}/renew"), 409, "lease_expired")
    assert_error(_submit(ann, clip_id), 409, "lease_expired")
    assert _sketch_count(api) == 0


def test_idempotent_retry_stores_one_row(api: Api) -> None:
    (clip_id,) = api.clips(1)
    ann = api.login("ann", "contractor")
    ann.get("/api/v1/sketch-queue/next")
    first = _submit(ann, clip_id, key="retry-me")
    assert first.status_code == 201, first.text
    stored = first.json()
    assert stored["values"] == VALUES and stored["time_spent_s"] == 42.5
    for _ in range(3):
        again = _submit(ann, clip_id, key="retry-me")
        assert again.status_code == 200 and again.json() == stored
    assert _sketch_count(api) == 1
    # The same key for a different sketch is a conflict, not a silent success.
    other = _submit(ann, clip_id, values=[0.0] * 50, key="retry-me")
    assert_error(other, 409, "idempotency_key_reused")
    # A new key for a clip already sketched is refused too.
    assert_error(_submit(ann, clip_id, key="new-key"), 409, "already_sketched")
    assert _sketch_count(api) == 1
    with api.db() as session:
        audit = session.scalars(select(AuditEntry).where(AuditEntry.action == "sketch.create"))
        entries = list(audit)
    assert len(entries) == 1 and entries[0].request_id == first.headers["x-request-id"]


def test_the_same_sketch_committed_elsewhere_meanwhile_is_answered_as_a_retry(
    api: Api, database_url: str
) -> None:
    # Another server process stores the same submission (same key) while this one writes
    # it: the unique key decides, this server answers with the stored sketch (200), one row.
    (clip_id,) = api.clips(1)
    ann = api.login("ann", "contractor")
    ann.get("/api/v1/sketch-queue/next")
    with api.db() as session:
        lease = session.scalars(select(SketchAssignment)).one()
    other_process = make_engine(database_url)
    try:
        with other_process.connect() as conn, ThreadPoolExecutor(1) as pool:
            transaction = conn.begin()
            conn.execute(
                insert(Sketch.__table__).values(
                    clip_id=clip_id,
                    contractor_id=lease.contractor_id,
                    assignment_id=lease.id,
                    values=VALUES,
                    time_spent_s=42.5,
                    idempotency_key="raced",
                    created_at=datetime.now(UTC),
                )
            )
            answer = pool.submit(_submit, ann, clip_id, key="raced")
            time.sleep(0.5)
            # The server's write waits on the other transaction (SQLite: its write lock;
            # PostgreSQL: the unique index), so nothing has been answered yet.
            assert not answer.done()
            transaction.commit()
            response = answer.result(timeout=60)
    finally:
        other_process.dispose()
    assert response.status_code == 200, response.text
    assert response.json()["values"] == VALUES
    assert _sketch_count(api) == 1


@pytest.mark.parametrize(
    ("values", "why"),
    [
        ([0.1] * 49, "too short"),
        ([0.1] * 51, "too long"),
        ([], "empty"),
        ([0.1] * 49 + [1.5], "above 1"),
        ([-1.01] + [0.1] * 49, "below -1"),
        ([0.1] * 49 + ["0.5"], "a string"),
        ([0.1] * 49 + [None], "null"),
        ([0.1] * 49 + [True], "a boolean"),
    ],
)
def test_invalid_sketches_are_rejected_and_nothing_is_stored(
    sqlite_api: Api, values: list, why: str
) -> None:
    api = sqlite_api
    (clip_id,) = api.clips(1)
    ann = api.login("ann", "contractor")
    ann.get("/api/v1/sketch-queue/next")
    response = _submit(ann, clip_id, values=values)
    assert response.status_code == 422, (why, response.text)
    assert_error(response, 422)
    assert _sketch_count(api) == 0
    # The lease is still usable afterwards.
    assert _submit(ann, clip_id).status_code == 201


def test_nan_infinity_and_malformed_bodies_are_rejected(api: Api) -> None:
    (clip_id,) = api.clips(1)
    ann = api.login("ann", "contractor")
    ann.get("/api/v1/sketch-queue/next")
    url = f"/api/v1/clips/{clip_id}/sketches"
    headers = {"Idempotency-Key": "k", "Content-Type": "application/json"}
    for literal in ("NaN", "Infinity", "-Infinity"):
        raw = '{"values": [' + ", ".join(["0.1"] * 49 + [literal]) + "]}"
        assert_error(ann.post(url, content=raw, headers=headers), 422)
    assert_error(ann.post(url, content=b"{not json", headers=headers), 422)
    unknown = {"values": VALUES, "colour": "red"}
    assert_error(ann.post(url, json=unknown, headers={"Idempotency-Key": "k"}), 422)
    no_key = ann.post(url, json={"values": VALUES})
    assert_error(no_key, 422)
    long_key = ann.post(url, json={"values": VALUES}, headers={"Idempotency-Key": "x" * 129})
    assert_error(long_key, 422)
    assert _sketch_count(api) == 0


def test_sketches_need_a_live_lease_of_ones_own(api: Api) -> None:
    clip_a, clip_b = api.clips(2)
    ann = api.login("ann", "contractor")
    bob = api.login("bob", "contractor")
    assert ann.get("/api/v1/sketch-queue/next").json()["clip_id"] == clip_a
    # Bob holds no lease on ann's clip (nor on any clip yet).
    assert_error(_submit(bob, clip_a), 409, "no_lease")
    assert_error(_submit(ann, clip_b), 409, "no_lease")
    # Without a lease, bad values say nothing of the clip either (not its length).
    probe = assert_error(_submit(bob, clip_a, values=[0.0]), 409, "no_lease")
    assert "frames" not in probe["message"]
    assert_error(_submit(ann, 999_999), 404, "not_found")
    assert _sketch_count(api) == 0
    # Operators do not sketch.
    olga = api.login("olga", "operator")
    assert_error(_submit(olga, clip_a), 403, "forbidden")


def test_contractors_never_see_other_peoples_sketches_or_clips(api: Api) -> None:
    clip_a, clip_b = api.clips(2)
    ann = api.login("ann", "contractor")
    ann.get("/api/v1/sketch-queue/next")
    assert _submit(ann, clip_a).status_code == 201
    bob = api.login("bob", "contractor")
    for path in ("/api/v1/sketches", "/api/v1/sketches/1", "/api/v1/sketches/export.csv"):
        assert_error(bob.get(path), 403, "forbidden")
    # Clips not leased to bob are invisible to him, media included.
    for suffix in ("", "/sprite", "/video.mp4"):
        assert_error(bob.get(f"/api/v1/clips/{clip_a}{suffix}"), 404)
    assert ann.get(f"/api/v1/clips/{clip_a}").status_code == 200
    assert_error(ann.get(f"/api/v1/clips/{clip_b}"), 404)
    assert_error(ann.get("/api/v1/clips"), 403)


def test_clip_media_sprite_and_h264_video(sqlite_api: Api) -> None:
    api = sqlite_api
    (clip_id,) = api.clips(1, length=37)
    ann = api.login("ann", "contractor")
    ann.get("/api/v1/sketch-queue/next")

    sprite = ann.get(f"/api/v1/clips/{clip_id}/sprite")
    assert sprite.status_code == 200 and sprite.headers["content-type"] == "image/png"
    assert sprite.headers["x-frame-count"] == "37"
    assert (sprite.headers["x-sprite-columns"], sprite.headers["x-sprite-rows"]) == ("10", "4")
    assert "immutable" in sprite.headers["cache-control"]
    image = np.asarray(Image.open(io.BytesIO(sprite.content)).convert("RGB"))
    assert image.shape == (4 * 72, 10 * 96, 3)
    frames = api.frames(37, seed=0)
    # Lossless: frame 23 is at row 2, column 3, pixel for pixel.
    assert np.array_equal(image[2 * 72 : 3 * 72, 3 * 96 : 4 * 96], frames[23])
    cached = ann.get(
        f"/api/v1/clips/{clip_id}/sprite", headers={"If-None-Match": sprite.headers["etag"]}
    )
    assert cached.status_code == 304

    video = ann.get(f"/api/v1/clips/{clip_id}/video.mp4")
    assert video.status_code == 200 and video.headers["content-type"] == "video/mp4"
    data = video.content
    assert data.index(b"moov") < data.index(b"mdat")  # +faststart: playable while loading
    with av.open(io.BytesIO(data)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264"
        assert stream.codec_context.pix_fmt == "yuv420p"
        assert (stream.width % 2, stream.height % 2) == (0, 0)
        assert sum(1 for _ in container.decode(stream)) == 37


def test_operators_see_clips_with_provenance(api: Api) -> None:
    (clip_id,) = api.clips(1)
    olga = api.login("olga", "operator")
    listed = olga.get("/api/v1/clips").json()
    assert listed["total"] == 1 and listed["items"][0]["provenance"] == {"kind": "test", "index": 0}
    assert olga.get(f"/api/v1/clips/{clip_id}/sprite").status_code == 200


def test_racing_contractors_never_overfill_a_clip(api: Api) -> None:
    """Ten contractors ask for the one slot of one clip at once: exactly one gets it."""
    from concurrent.futures import ThreadPoolExecutor

    from backend.store.sketches import next_assignment
    from backend.tables import User

    (clip_id,) = api.clips(1, wanted=1)
    ids = [api.user(f"c{i}", "contractor").id for i in range(10)]

    def take(user_id: int) -> int | None:
        with api.db() as session:
            assignment = next_assignment(
                session, contractor_id=user_id, lease_minutes=10, default_wanted=1
            )
            return assignment.clip_id if assignment else None

    with ThreadPoolExecutor(max_workers=10) as pool:
        got = list(pool.map(take, ids))
    assert got.count(clip_id) == 1 and got.count(None) == 9, got
    with api.db() as session:
        assert session.scalar(select(func.count()).select_from(SketchAssignment)) == 1
        assert session.scalar(select(func.count()).select_from(User)) == 10


def test_one_contractor_racing_itself_holds_one_live_lease(api: Api) -> None:
    """Ten requests for the next clip at once with one contractor's token (a double-firing
    client, a hoarder): all get the same lease, and the database holds one live lease.

    Issue 26: on PostgreSQL each request saw no lease yet and took its own clip (6, 3 and 4
    live leases in three tries); the database now refuses a second live lease itself.
    """
    import threading

    api.clips(30)
    for attempt in range(3):
        user = api.user(f"racer{attempt}", "contractor")
        token = api.token(user.username, ["read", "write"])
        barrier = threading.Barrier(10)

        def take(_: int, token: str = token, barrier: threading.Barrier = barrier) -> int:
            client = api.client()
            client.headers["Authorization"] = f"Bearer {token}"
            barrier.wait()
            response = client.get("/api/v1/sketch-queue/next")
            assert response.status_code == 200, response.text
            return response.json()["id"]

        with ThreadPoolExecutor(max_workers=10) as pool:
            got = set(pool.map(take, range(10)))
        assert len(got) == 1, f"try {attempt}: {len(got)} distinct leases {sorted(got)}"
        with api.db() as session:
            live = session.scalar(
                select(func.count())
                .select_from(SketchAssignment)
                .where(
                    SketchAssignment.contractor_id == user.id,
                    SketchAssignment.completed_at.is_(None),
                    SketchAssignment.expires_at > datetime.now(UTC),
                )
            )
        assert live == 1


def test_a_second_live_lease_is_refused_by_the_database(api: Api) -> None:
    """Not only a check before the insert: the table itself refuses two open leases."""
    from sqlalchemy.exc import IntegrityError

    clip_a, clip_b = api.clips(2)
    user = api.user("ann", "contractor")
    now = datetime.now(UTC)
    with api.db() as session:
        session.add(
            SketchAssignment(
                clip_id=clip_a, contractor_id=user.id, expires_at=now + timedelta(minutes=5)
            )
        )
    with pytest.raises(IntegrityError):
        with api.db() as session:
            session.add(
                SketchAssignment(
                    clip_id=clip_b, contractor_id=user.id, expires_at=now + timedelta(minutes=5)
                )
            )


def test_an_expired_lease_gives_way_to_the_next_clip(api: Api) -> None:
    clip_a, clip_b = api.clips(2)
    ann = api.login("ann", "contractor")
    first = ann.get("/api/v1/sketch-queue/next").json()
    assert first["clip_id"] == clip_a
    with api.db() as session:
        session.execute(
            update(SketchAssignment).values(expires_at=datetime.now(UTC) - timedelta(seconds=1))
        )
    second = ann.get("/api/v1/sketch-queue/next")
    assert second.status_code == 200, second.text
    assert second.json()["clip_id"] == clip_b
    assert_error(ann.post(f"/api/v1/sketch-queue/{first['id']}/renew"), 409, "lease_expired")
