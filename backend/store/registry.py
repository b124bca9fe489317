"""The model registry and evaluation results (written by the training and evaluation jobs)."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from backend.store.audit import add_audited, check_hash
from backend.tables import Evaluation, TrainedModel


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
    check_hash(checkpoint_artifact, "checkpoint_artifact")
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
    add_audited(
        session,
        model,
        actor_id=created_by,
        action="model.register",
        target="model",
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
    add_audited(
        session,
        evaluation,
        actor_id=created_by,
        action="evaluation.create",
        target="evaluation",
        details={"kind": kind, "model_id": model_id, "policy": policy, "job_id": job_id},
    )
    return evaluation
