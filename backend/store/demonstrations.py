"""Demonstrations: episodes people recorded in the arena (``models.data`` calls one a
Trajectory; its export file is ``backend.exports.write_trajectory``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import Select
from sqlalchemy.orm import Session

from backend.artifacts import ArtifactStore
from backend.store.audit import add_audited, check_hash
from backend.store.stats import action_statistics
from backend.tables import Demonstration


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
    check_hash(frames_artifact, "frames_artifact")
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
    add_audited(
        session,
        demo,
        actor_id=contractor_id,
        action="demonstration.create",
        target="demonstration",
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
