"""Query rounds and their clips: what people sketch (``models.synthesis`` calls a clip a
Query; the objectives are ``models.vocabulary.OBJECTIVES``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.core.errors import NotFound
from backend.store.audit import add_audited, audit, check_hash
from backend.tables import MAX_CLIP_FRAMES, Clip, QueryRound, TrainedModel
from models.vocabulary import OBJECTIVES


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
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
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
    add_audited(
        session,
        round_,
        actor_id=created_by,
        action="round.create",
        target="round",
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
        check_hash(spec.frames_artifact, "frames_artifact")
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
