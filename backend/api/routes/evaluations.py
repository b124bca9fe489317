"""Evaluation results (written by evaluation jobs)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query
from sqlalchemy import select

from backend.api.deps import Pagination, SessionDep, get_or_404, paginate, require
from backend.api.schemas import IdPath, IdQuery, Out, Page, UtcDatetime
from backend.core.permissions import Permission
from backend.tables import Evaluation

router = APIRouter(
    prefix="/evaluations",
    tags=["evaluations"],
    dependencies=[Depends(require(Permission.evaluations_read))],
)


class EvaluationOut(Out):
    """One evaluation: what was evaluated, how, and the metrics."""

    id: int
    kind: str
    model_id: int | None
    policy: str
    variant: str | None
    metrics: dict[str, Any]
    config: dict[str, Any]
    job_id: int | None
    created_by: int | None
    created_at: UtcDatetime


@router.get("", response_model=Page[EvaluationOut])
def list_evaluations(
    session: SessionDep,
    page: Pagination,
    kind: Annotated[str | None, Query(max_length=32)] = None,
    model_id: IdQuery = None,
    policy: Annotated[str | None, Query(max_length=64)] = None,
    variant: Annotated[str | None, Query(max_length=64)] = None,
) -> Page[EvaluationOut]:
    """List evaluations, newest first."""
    query = select(Evaluation)
    if kind is not None:
        query = query.where(Evaluation.kind == kind)
    if model_id is not None:
        query = query.where(Evaluation.model_id == model_id)
    if policy is not None:
        query = query.where(Evaluation.policy == policy)
    if variant is not None:
        query = query.where(Evaluation.variant == variant)
    query = query.order_by(Evaluation.id.desc())
    return Page(**paginate(session, query, page, EvaluationOut.model_validate))


@router.get("/{evaluation_id}", response_model=EvaluationOut)
def read_evaluation(evaluation_id: IdPath, session: SessionDep) -> EvaluationOut:
    """One evaluation."""
    evaluation = get_or_404(session, Evaluation, evaluation_id, "evaluation")
    return EvaluationOut.model_validate(evaluation)
