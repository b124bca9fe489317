"""Sketches: the sketch queue's leases on clips, and sketch submission.

A contractor takes the next clip (:func:`next_assignment`) under a renewable lease and submits
one value per frame for it. Submission is two steps so that the write transaction stays
short: :func:`prepare_sketch` checks (reads only), :func:`write_sketch` writes;
``backend.group_commit`` runs them for many sketches per commit. The exports of sketches are
``backend.exports.write_sketches_npz``; their statistics ``backend.store.stats``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import and_, bindparam, exists, func, insert, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.core.errors import ApiError, Conflict, NotFound
from backend.store.audit import audit, utcnow
from backend.tables import AuditEntry, Clip, Sketch, SketchAssignment

# -- the sketch queue ---------------------------------------------------------------------------


def _taken(now: datetime):  # noqa: ANN202
    """Assignments that use up one of a clip's sketch slots: sketched, or leased and live."""
    return or_(SketchAssignment.completed_at.is_not(None), SketchAssignment.expires_at > now)


def _slots_left(clip_id_column, now: datetime, default_wanted: int):  # noqa: ANN001, ANN202
    taken = (
        select(func.count())
        .select_from(SketchAssignment)
        .where(SketchAssignment.clip_id == clip_id_column, _taken(now))
        .scalar_subquery()
    )
    return func.coalesce(Clip.sketches_wanted, default_wanted) - taken


def next_assignment(
    session: Session,
    *,
    contractor_id: int,
    lease_minutes: float,
    default_wanted: int,
) -> SketchAssignment | None:
    """Lease the next clip for a contractor, or return the live lease they hold already.

    Never a clip this contractor was ever assigned (a unique constraint backs this), never
    more live leases plus sketches per clip than it wants. Oldest clips first. On
    PostgreSQL the candidate clip row is locked (``FOR UPDATE SKIP LOCKED``) while its
    slots are recounted, so two contractors racing for the last slot do not both get it;
    SQLite's ``BEGIN IMMEDIATE`` serialises the whole transaction instead.
    """
    now = utcnow()
    held = _held_assignment(session, contractor_id, now)
    if held is not None:
        return held
    # The contractor's expired leases make way: the table allows one open lease per
    # contractor (a partial unique index), so that concurrent requests cannot take several.
    session.execute(
        update(SketchAssignment)
        .where(
            SketchAssignment.contractor_id == contractor_id,
            SketchAssignment.completed_at.is_(None),
            SketchAssignment.released_at.is_(None),
            SketchAssignment.expires_at <= now,
        )
        .values(released_at=now)
    )
    mine = exists().where(
        SketchAssignment.clip_id == Clip.id, SketchAssignment.contractor_id == contractor_id
    )
    candidates = select(Clip.id).where(~mine, _slots_left(Clip.id, now, default_wanted) > 0)
    postgres = session.get_bind().dialect.name == "postgresql"
    for clip_id in session.scalars(candidates.order_by(Clip.id).limit(20)).all():
        if postgres:
            locked = session.scalar(
                select(Clip.id).where(Clip.id == clip_id).with_for_update(skip_locked=True)
            )
            if locked is None:
                continue
            left = session.scalar(
                select(_slots_left(Clip.id, now, default_wanted)).where(Clip.id == clip_id)
            )
            if not left or left <= 0:
                continue
        assignment = SketchAssignment(
            clip_id=clip_id,
            contractor_id=contractor_id,
            leased_at=now,
            expires_at=now + timedelta(minutes=lease_minutes),
        )
        try:
            with session.begin_nested():
                session.add(assignment)
                session.flush()
        except IntegrityError:
            # A request of the same contractor committed a lease meanwhile (PostgreSQL waits
            # for it at the unique index, then refuses this one): answer with that lease.
            held = _held_assignment(session, contractor_id, utcnow())
            if held is not None:
                return held
            continue
        _audit_lease(session, assignment, "assignment.create")
        return assignment
    return None


def _audit_lease(session: Session, assignment: SketchAssignment, action: str) -> None:
    audit(
        session,
        actor_id=assignment.contractor_id,
        action=action,
        target=f"clip:{assignment.clip_id}",
        details={"assignment_id": assignment.id},
    )


def _held_assignment(
    session: Session, contractor_id: int, now: datetime
) -> SketchAssignment | None:
    return session.scalar(
        select(SketchAssignment)
        .where(
            SketchAssignment.contractor_id == contractor_id,
            SketchAssignment.completed_at.is_(None),
            SketchAssignment.released_at.is_(None),
            SketchAssignment.expires_at > now,
        )
        .order_by(SketchAssignment.id)
        .limit(1)
    )


def renew_assignment(
    session: Session, *, assignment_id: int, contractor_id: int, lease_minutes: float
) -> SketchAssignment:
    """Extend a live lease by ``lease_minutes`` from now."""
    assignment = session.get(SketchAssignment, assignment_id)
    if assignment is None or assignment.contractor_id != contractor_id:
        raise NotFound(f"No assignment {assignment_id} of yours.")
    now = utcnow()
    if assignment.completed_at is not None:
        raise Conflict("This clip is sketched already; take the next one.", code="already_sketched")
    if assignment.expires_at <= now:
        raise Conflict(
            "This lease has expired and the clip may be someone else's now; take the next one.",
            code="lease_expired",
        )
    assignment.expires_at = now + timedelta(minutes=lease_minutes)
    _audit_lease(session, assignment, "assignment.renew")
    session.flush()
    return assignment


# -- submission ---------------------------------------------------------------------------------


class InvalidSketch(ApiError):
    """The sketch values do not fit the clip."""

    status = 422
    code = "invalid_sketch"


def check_sketch_values(values: Sequence[float], length: int) -> list[float]:
    """The values as floats if there is one finite value in [-1, 1] per clip frame."""
    if len(values) != length:
        raise InvalidSketch(
            f"This clip has {length} frames, so a sketch needs {length} values; got {len(values)}.",
            details={"expected": length, "got": len(values)},
        )
    out = []
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise InvalidSketch(f"values[{i}] is {v!r}; every value must be a finite number.")
        if not -1.0 <= v <= 1.0:
            raise InvalidSketch(f"values[{i}] is {v}; every value must be within [-1, 1].")
        out.append(float(v))
    return out


# The sketch submission path runs hundreds of times a second: its statements are built once
# (with bind parameters) instead of per request, which halves its SQLAlchemy overhead.
_SKETCH_BY_KEY = select(Sketch).where(
    Sketch.contractor_id == bindparam("contractor_id"),
    Sketch.idempotency_key == bindparam("key"),
)
_CLIP_AND_ASSIGNMENT = (
    select(
        Clip.length,
        SketchAssignment.id,
        SketchAssignment.completed_at,
        SketchAssignment.expires_at,
    )
    .outerjoin(
        SketchAssignment,
        and_(
            SketchAssignment.clip_id == Clip.id,
            SketchAssignment.contractor_id == bindparam("contractor_id"),
        ),
    )
    .where(Clip.id == bindparam("clip_id"))
)
_ASSIGNMENTS = SketchAssignment.__table__
_COMPLETE_LEASE = (
    update(_ASSIGNMENTS)
    .where(
        _ASSIGNMENTS.c.id == bindparam("assignment_id"),
        _ASSIGNMENTS.c.completed_at.is_(None),
        _ASSIGNMENTS.c.expires_at > bindparam("now"),
    )
    .values(completed_at=bindparam("now"))
)
_INSERT_SKETCH = insert(Sketch.__table__).returning(Sketch.__table__.c.id)
_INSERT_AUDIT = insert(AuditEntry.__table__)


def find_sketch_by_key(session: Session, *, contractor_id: int, key: str) -> Sketch | None:
    """The sketch a contractor stored with this idempotency key, if any."""
    return session.scalar(_SKETCH_BY_KEY, {"contractor_id": contractor_id, "key": key})


@dataclass(frozen=True)
class SketchPlan:
    """A checked sketch, ready to write: what :func:`prepare_sketch` found."""

    contractor_id: int
    clip_id: int
    assignment_id: int
    values: list[float]
    time_spent_s: float | None
    idempotency_key: str


def prepare_sketch(
    session: Session,
    *,
    contractor_id: int,
    clip_id: int,
    values: Sequence[float],
    time_spent_s: float | None,
    idempotency_key: str,
) -> Sketch | SketchPlan:
    """Check a sketch submission without writing: the stored sketch (a retry) or a plan.

    A retry with the same idempotency key (same clip, same values) gets the stored sketch;
    the same key for a different sketch is a conflict. Otherwise the values must fit the
    clip and the caller must hold a live lease on it. Only reads, so it can run in a
    read-only transaction before the short write one (:func:`write_sketch`).
    """
    stored = find_sketch_by_key(session, contractor_id=contractor_id, key=idempotency_key)
    if stored is not None:
        if stored.clip_id != clip_id or [float(v) for v in values] != stored.values:
            raise Conflict(
                "This Idempotency-Key was used for a different sketch; use a new key for a new "
                "sketch.",
                code="idempotency_key_reused",
            )
        return stored
    # The clip and the caller's assignment on it in one query.
    assignment = session.execute(
        _CLIP_AND_ASSIGNMENT, {"contractor_id": contractor_id, "clip_id": clip_id}
    ).first()
    if assignment is None:
        raise NotFound(f"No clip {clip_id}.")
    # The lease first: a clip one was not given says nothing about itself (not its length).
    if assignment.id is None:
        raise Conflict(
            f"You hold no lease on clip {clip_id}; take clips from GET /api/v1/sketch-queue/next.",
            code="no_lease",
        )
    clean = check_sketch_values(values, assignment.length)
    if assignment.completed_at is not None:
        raise Conflict(f"You sketched clip {clip_id} already.", code="already_sketched")
    if assignment.expires_at <= utcnow():
        raise _lease_expired(clip_id)
    return SketchPlan(
        contractor_id=contractor_id,
        clip_id=clip_id,
        assignment_id=assignment.id,
        values=clean,
        time_spent_s=time_spent_s,
        idempotency_key=idempotency_key,
    )


def _lease_expired(clip_id: int) -> Conflict:
    return Conflict(
        f"Your lease on clip {clip_id} expired; renew leases before they run out.",
        code="lease_expired",
    )


def write_sketch(session: Session, *, plan: SketchPlan) -> Sketch:
    """Write a prepared sketch: complete the lease (if still live), insert sketch and audit.

    Three statements, so the write transaction (SQLite's one writer) stays short. The
    lease update is conditional, so a lease that expired or was used since
    :func:`prepare_sketch` is a conflict; a concurrent retry with the same key hits the
    unique constraint (``IntegrityError``: prepare again to get the stored sketch).
    """
    now = utcnow()
    completed = session.execute(_COMPLETE_LEASE, {"assignment_id": plan.assignment_id, "now": now})
    if completed.rowcount != 1:
        raise _lease_expired(plan.clip_id)
    row = {
        "clip_id": plan.clip_id,
        "contractor_id": plan.contractor_id,
        "assignment_id": plan.assignment_id,
        "values": plan.values,
        "time_spent_s": plan.time_spent_s,
        "idempotency_key": plan.idempotency_key,
        "created_at": now,
    }
    sketch_id = session.execute(_INSERT_SKETCH, row).scalar_one()
    session.execute(
        _INSERT_AUDIT,
        {
            "at": now,
            "user_id": plan.contractor_id,
            "action": "sketch.create",
            "target": f"sketch:{sketch_id}",
            "request_id": session.info.get("request_id"),
            "details": {"clip_id": plan.clip_id, "assignment_id": plan.assignment_id},
            "note": None,
        },
    )
    return Sketch(id=sketch_id, **row)
