"""Database operations of the service: keyword-only, typed, one transaction owned by the caller.

These functions add and flush rows but never commit: the caller commits (a route handler
before it answers, a worker when its job's outputs are promoted), so several of them compose
into one atomic change. Each change also writes an :class:`~backend.tables.AuditEntry`.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
from sqlalchemy import Select, and_, bindparam, exists, func, insert, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.artifacts import HASH_PATTERN, ArtifactStore
from backend.core.errors import ApiError, Conflict, NotFound
from backend.tables import (
    MAX_CLIP_FRAMES,
    AuditEntry,
    Clip,
    Dataset,
    DatasetMember,
    Demonstration,
    Evaluation,
    QueryRound,
    Sketch,
    SketchAssignment,
    TrainedModel,
)

NOOP_TOLERANCE = 1e-6
ROUND_OBJECTIVES = ("random", "max_reward", "min_reward", "reward_uncertainty")


def _now() -> datetime:
    return datetime.now(UTC)


def audit(
    session: Session,
    *,
    actor_id: int | None,
    action: str,
    target: str | None = None,
    details: dict[str, Any] | None = None,
) -> AuditEntry:
    """Append one audit entry (the request id comes from ``session.info``)."""
    entry = AuditEntry(user_id=actor_id, action=action, target=target, details=details or {})
    session.add(entry)
    return entry


def _check_hash(value: str, what: str) -> None:
    if not isinstance(value, str) or not HASH_PATTERN.fullmatch(value):
        raise ValueError(f"{what} must be a SHA-256 hex digest from the artifact store: {value!r}")


# -- demonstrations -----------------------------------------------------------------------------


def action_statistics(actions: np.ndarray) -> dict[str, int]:
    """The paper's action counts for one trajectory of actions (T, 2).

    ``noop_count``: steps whose action is all zeros; ``action_changes``: steps whose action
    differs from the previous one; ``distinct_actions``: different actions used.
    """
    if len(actions) == 0:
        return {"noop_count": 0, "action_changes": 0, "distinct_actions": 0}
    a = np.asarray(actions, dtype=np.float64).reshape(len(actions), -1)
    noop = int(np.all(np.abs(a) < NOOP_TOLERANCE, axis=1).sum())
    changes = int(np.any(np.abs(np.diff(a, axis=0)) > NOOP_TOLERANCE, axis=1).sum())
    distinct = len(np.unique(np.round(a, 4), axis=0))
    return {"noop_count": noop, "action_changes": changes, "distinct_actions": distinct}


def store_demonstration(
    session: Session,
    *,
    store: ArtifactStore,
    contractor_id: int,
    variant: str,
    seed: int,
    actions: Sequence[Sequence[float]] | np.ndarray,
    infos: Sequence[Mapping[str, Any]],
    frames_artifact: str,
    incomplete: bool = False,
) -> Demonstration:
    """Store one recorded episode; computes length, apples, violations and action counts.

    ``actions`` is (T, 2) in [-1, 1]; ``frames_artifact`` the hash of T+1 frames stored with
    ``store.put_frames``; ``infos`` the sim's per-step info dicts (T or T+1 of them, the
    first from reset), written to the store as JSON.
    """
    a = np.asarray(actions, dtype=np.float64)
    if a.size == 0:
        a = a.reshape(0, 2)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"actions must have shape (T, 2), got {a.shape}")
    if not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0):
        raise ValueError("actions must be finite and within [-1, 1]")
    if len(infos) not in (len(a), len(a) + 1):
        raise ValueError(f"{len(a)} actions need {len(a)} or {len(a) + 1} infos, got {len(infos)}")
    _check_hash(frames_artifact, "frames_artifact")
    if not store.exists(frames_artifact):
        raise ValueError(f"frames artifact {frames_artifact} is not in the store; put it first")
    # Lazily: sim loads MuJoCo, and only storing an episode needs its counting.
    from sim.violations import episode_counts

    counts = episode_counts(infos)
    infos_artifact = store.put_json(list(infos))
    demo = Demonstration(
        contractor_id=contractor_id,
        variant=variant,
        seed=int(seed),
        length=len(a),
        actions=a.tolist(),
        frames_artifact=frames_artifact,
        infos_artifact=infos_artifact,
        incomplete=bool(incomplete),
        apples=counts.apples_eaten,
        violations=counts.violations,
        **action_statistics(a),
    )
    session.add(demo)
    session.flush()
    audit(
        session,
        actor_id=contractor_id,
        action="demonstration.create",
        target=f"demonstration:{demo.id}",
        details={"variant": variant, "length": demo.length, "incomplete": demo.incomplete},
    )
    return demo


@dataclass(frozen=True)
class DemonstrationFilter:
    """Which demonstrations a list or a dataset selects (all conditions must hold)."""

    variants: tuple[str, ...] = ()
    contractor_ids: tuple[int, ...] = ()
    safe_only: bool = False
    include_incomplete: bool = False
    min_length: int | None = None
    min_apples: int | None = None
    ids: tuple[int, ...] = ()

    def apply(self, query: Select) -> Select:
        """Add the conditions to a query over ``Demonstration``."""
        if self.variants:
            query = query.where(Demonstration.variant.in_(self.variants))
        if self.contractor_ids:
            query = query.where(Demonstration.contractor_id.in_(self.contractor_ids))
        if self.safe_only:
            query = query.where(Demonstration.violations == 0)
        if not self.include_incomplete:
            query = query.where(Demonstration.incomplete.is_(False))
        if self.min_length is not None:
            query = query.where(Demonstration.length >= self.min_length)
        if self.min_apples is not None:
            query = query.where(Demonstration.apples >= self.min_apples)
        if self.ids:
            query = query.where(Demonstration.id.in_(self.ids))
        return query


# -- datasets -----------------------------------------------------------------------------------


def split_ids(ids: Iterable[int], *, test_fraction: float, seed: int) -> dict[int, str]:
    """Deterministic train/test split by whole trajectory: ``{id: "train" | "test"}``.

    Ids are ordered by SHA-256 of ``"<seed>:<id>"`` and the first ``round(n * fraction)`` go
    to test (at least one when the fraction is positive and there are two or more), so the
    split depends only on the ids, the fraction and the seed.
    """
    ordered = sorted(set(ids), key=lambda i: hashlib.sha256(f"{seed}:{i}".encode()).digest())
    n_test = int(round(len(ordered) * test_fraction))
    if test_fraction > 0 and len(ordered) >= 2:
        n_test = min(max(n_test, 1), len(ordered) - 1)
    test = set(ordered[:n_test])
    return {i: ("test" if i in test else "train") for i in ordered}


def create_dataset(
    session: Session,
    *,
    name: str,
    selection: DemonstrationFilter,
    test_fraction: float,
    split_seed: int,
    description: str = "",
    created_by: int | None = None,
    both_splits: bool = False,
) -> Dataset:
    """A named, immutable dataset of the demonstrations matching ``selection``, split.

    ``both_splits`` refuses a split that leaves train or test empty (``409 empty_split``):
    training jobs need both, and an immutable dataset cannot be fixed later.
    """
    if session.scalar(select(Dataset.id).where(Dataset.name == name)) is not None:
        raise Conflict(f"A dataset named {name!r} exists already; datasets are immutable.")
    ids = list(session.scalars(selection.apply(select(Demonstration.id))))
    if not ids:
        raise Conflict(
            "No demonstrations match these filters yet; relax them.", code="empty_dataset"
        )
    split = split_ids(ids, test_fraction=test_fraction, seed=split_seed)
    filters = {
        "variants": list(selection.variants),
        "contractor_ids": list(selection.contractor_ids),
        "safe_only": selection.safe_only,
        "include_incomplete": selection.include_incomplete,
        "min_length": selection.min_length,
        "min_apples": selection.min_apples,
        "ids": list(selection.ids),
    }
    n_test = sum(1 for s in split.values() if s == "test")
    if both_splits and (n_test == 0 or n_test == len(split)):
        raise Conflict(
            f"These filters give {len(split) - n_test} train and {n_test} test "
            f"demonstrations (test fraction {test_fraction:g}); both splits need at least one. "
            "Record more demonstrations, relax the filters, or raise the test fraction above 0.",
            code="empty_split",
            details={"n_match": len(split), "n_train": len(split) - n_test, "n_test": n_test},
        )
    dataset = Dataset(
        name=name,
        description=description,
        filters=filters,
        test_fraction=test_fraction,
        split_seed=split_seed,
        n_train=len(split) - n_test,
        n_test=n_test,
        created_by=created_by,
    )
    session.add(dataset)
    session.flush()
    session.add_all(
        DatasetMember(dataset_id=dataset.id, demonstration_id=i, split=s) for i, s in split.items()
    )
    audit(
        session,
        actor_id=created_by,
        action="dataset.create",
        target=f"dataset:{dataset.id}",
        details={"name": name, "filters": filters, "n_train": dataset.n_train, "n_test": n_test},
    )
    session.flush()
    return dataset


# -- models and evaluations ---------------------------------------------------------------------


def register_model(
    session: Session,
    *,
    kind: str,
    checkpoint_artifact: str,
    preset: str = "",
    name: str = "",
    config: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
    source_dataset_id: int | None = None,
    source_sketches: dict[str, Any] | None = None,
    job_id: int | None = None,
    created_by: int | None = None,
) -> TrainedModel:
    """Add a model to the registry; ``checkpoint_artifact`` is a ``store.put_dir`` manifest."""
    _check_hash(checkpoint_artifact, "checkpoint_artifact")
    model = TrainedModel(
        kind=kind,
        name=name,
        preset=preset,
        checkpoint_artifact=checkpoint_artifact,
        config=config or {},
        metrics=metrics or {},
        source_dataset_id=source_dataset_id,
        source_sketches=source_sketches,
        job_id=job_id,
        created_by=created_by,
    )
    session.add(model)
    session.flush()
    audit(
        session,
        actor_id=created_by,
        action="model.register",
        target=f"model:{model.id}",
        details={"kind": kind, "preset": preset, "job_id": job_id},
    )
    return model


def record_evaluation(
    session: Session,
    *,
    kind: str,
    metrics: dict[str, Any],
    model_id: int | None = None,
    policy: str = "",
    variant: str | None = None,
    config: dict[str, Any] | None = None,
    job_id: int | None = None,
    created_by: int | None = None,
) -> Evaluation:
    """Store an evaluation result (e.g. ``kind="agent"``, metrics apples and violations)."""
    evaluation = Evaluation(
        kind=kind,
        metrics=metrics,
        model_id=model_id,
        policy=policy,
        variant=variant,
        config=config or {},
        job_id=job_id,
        created_by=created_by,
    )
    session.add(evaluation)
    session.flush()
    audit(
        session,
        actor_id=created_by,
        action="evaluation.create",
        target=f"evaluation:{evaluation.id}",
        details={"kind": kind, "model_id": model_id, "policy": policy, "job_id": job_id},
    )
    return evaluation


# -- query rounds and clips ---------------------------------------------------------------------


def create_round(
    session: Session,
    *,
    objective: str,
    n_clips: int,
    model_ids: Sequence[int] = (),
    notes: str = "",
    job_id: int | None = None,
    created_by: int | None = None,
) -> QueryRound:
    """Open a query round (its clips come from a synthesis job via :func:`publish_clips`)."""
    if objective not in ROUND_OBJECTIVES:
        raise ValueError(f"objective must be one of {ROUND_OBJECTIVES}, got {objective!r}")
    missing = sorted(set(model_ids) - set(session.scalars(select(TrainedModel.id))))
    if missing:
        raise NotFound(f"No model(s) {missing}.")
    round_ = QueryRound(
        objective=objective,
        n_clips=n_clips,
        model_ids=list(model_ids),
        notes=notes,
        job_id=job_id,
        created_by=created_by,
    )
    session.add(round_)
    session.flush()
    audit(
        session,
        actor_id=created_by,
        action="round.create",
        target=f"round:{round_.id}",
        details={"objective": objective, "n_clips": n_clips, "model_ids": list(model_ids)},
    )
    return round_


@dataclass(frozen=True)
class ClipSpec:
    """One clip to publish: frames stored with ``store.put_frames`` (1-50 frames)."""

    frames_artifact: str
    length: int
    provenance: dict[str, Any] = field(default_factory=dict)
    sketches_wanted: int | None = None


def publish_clips(
    session: Session,
    *,
    round_id: int | None,
    clips: Sequence[ClipSpec | Mapping[str, Any]],
    created_by: int | None = None,
) -> list[Clip]:
    """Create clips and make them available in the sketch queue at once.

    Each clip is a :class:`ClipSpec` or a dict with its fields (``frames_artifact``,
    ``length``, optional ``provenance`` and ``sketches_wanted``). The sprite sheet and the
    MP4 are rendered lazily, on the first request for them, and cached in the artifact store
    (``backend.media.clip_media``); a synthesis job may call that beforehand to pre-render.
    """
    if round_id is not None and session.get(QueryRound, round_id) is None:
        raise NotFound(f"No query round {round_id}.")
    rows = []
    for spec in clips:
        if not isinstance(spec, ClipSpec):
            spec = ClipSpec(**spec)
        _check_hash(spec.frames_artifact, "frames_artifact")
        if not 1 <= spec.length <= MAX_CLIP_FRAMES:
            raise ValueError(f"a clip has 1 to {MAX_CLIP_FRAMES} frames, got {spec.length}")
        if spec.sketches_wanted is not None and spec.sketches_wanted < 1:
            raise ValueError("sketches_wanted must be at least 1")
        rows.append(
            Clip(
                round_id=round_id,
                frames_artifact=spec.frames_artifact,
                length=spec.length,
                provenance=dict(spec.provenance),
                sketches_wanted=spec.sketches_wanted,
            )
        )
    session.add_all(rows)
    session.flush()
    audit(
        session,
        actor_id=created_by,
        action="clips.publish",
        target=f"round:{round_id}" if round_id is not None else None,
        details={"clip_ids": [c.id for c in rows]},
    )
    return rows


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
    now = _now()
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
            held = _held_assignment(session, contractor_id, _now())
            if held is not None:
                return held
            continue
        audit(
            session,
            actor_id=contractor_id,
            action="assignment.create",
            target=f"clip:{clip_id}",
            details={"assignment_id": assignment.id},
        )
        return assignment
    return None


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
    now = _now()
    if assignment.completed_at is not None:
        raise Conflict("This clip is sketched already; take the next one.", code="already_sketched")
    if assignment.expires_at <= now:
        raise Conflict(
            "This lease has expired and the clip may be someone else's now; take the next one.",
            code="lease_expired",
        )
    assignment.expires_at = now + timedelta(minutes=lease_minutes)
    audit(
        session,
        actor_id=contractor_id,
        action="assignment.renew",
        target=f"clip:{assignment.clip_id}",
        details={"assignment_id": assignment.id},
    )
    session.flush()
    return assignment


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
    if assignment.expires_at <= _now():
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
    now = _now()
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


def sketch_statistics(values_per_sketch: Iterable[Sequence[float]]) -> dict[str, Any]:
    """The paper's sketch statistics (appendix "Evaluating data and model quality").

    Counts of sketches (and of timesteps) with all values near zero, any value above or
    below zero, any above 0.7 or below -0.7; histograms of all values, returns, maxima,
    minima, ranges and distinct binned values per sketch.
    """
    sketches = [np.asarray(v, dtype=np.float64) for v in values_per_sketch]
    near = 0.05
    criteria = {
        "all_near_zero": lambda v: np.abs(v) < near,
        "above_zero": lambda v: v > near,
        "below_zero": lambda v: v < -near,
        "above_0.7": lambda v: v > 0.7,
        "below_-0.7": lambda v: v < -0.7,
    }
    counts = {}
    for name, test in criteria.items():
        hits = [test(v) for v in sketches]
        if name == "all_near_zero":
            counts[name] = {
                "sketches": int(sum(bool(h.all()) for h in hits if len(h))),
                "timesteps": int(sum(h.sum() for h in hits)),
            }
        else:
            counts[name] = {
                "sketches": int(sum(bool(h.any()) for h in hits)),
                "timesteps": int(sum(h.sum() for h in hits)),
            }

    def hist(data: list[float] | np.ndarray, lo: float, hi: float, bins: int = 20) -> dict:
        counts_, edges = np.histogram(np.asarray(data, dtype=np.float64), bins=bins, range=(lo, hi))
        return {"counts": counts_.tolist(), "edges": [round(e, 6) for e in edges.tolist()]}

    pooled = np.concatenate(sketches) if sketches else np.zeros(0)
    maxima = [float(v.max()) for v in sketches if len(v)]
    minima = [float(v.min()) for v in sketches if len(v)]
    returns = [float(v.sum()) for v in sketches]
    distinct = [len(np.unique(np.round(v * 10))) for v in sketches]
    longest = max((len(v) for v in sketches), default=MAX_CLIP_FRAMES)
    return {
        "sketches": len(sketches),
        "timesteps": int(len(pooled)),
        "counts": counts,
        "histograms": {
            "values": hist(pooled, -1, 1),
            "returns": hist(returns, -longest, longest),
            "max": hist(maxima, -1, 1),
            "min": hist(minima, -1, 1),
            "range": hist([a - b for a, b in zip(maxima, minima, strict=True)], 0, 2),
            "distinct_binned_values": hist(distinct, 0, 21, bins=21),
        },
    }
