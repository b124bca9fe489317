"""Query rounds: an objective, the models it uses, the clips it asks people to sketch."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, status
from pydantic import Field
from sqlalchemy import func, select

from backend.api.deps import Pagination, Principal, SessionDep, get_or_404, paginate, require
from backend.api.schemas import Body, DbId, IdPath, Out, Page, UtcDatetime
from backend.core.permissions import Permission
from backend.store.clips import create_round
from backend.tables import Clip, QueryRound, Sketch
from models.vocabulary import Objective

router = APIRouter(prefix="/rounds", tags=["rounds"])
Reader = Depends(require(Permission.rounds_read))


class RoundCreate(Body):
    """A new round (a synthesis job then publishes its clips)."""

    objective: Objective
    model_ids: list[DbId] = Field(default_factory=list, max_length=100)
    n_clips: int = Field(ge=1, le=10_000)
    notes: str = Field("", max_length=10_000)


class RoundOut(Out):
    """A query round and its progress."""

    id: int
    objective: str
    model_ids: list[int]
    n_clips: int
    notes: str
    job_id: int | None
    created_by: int | None
    created_at: UtcDatetime
    clips_published: int = 0
    sketches: int = 0


def _out(session: SessionDep, round_: QueryRound) -> RoundOut:
    out = RoundOut.model_validate(round_)
    out.clips_published = session.scalar(
        select(func.count()).select_from(Clip).where(Clip.round_id == round_.id)
    )
    out.sketches = session.scalar(
        select(func.count())
        .select_from(Sketch)
        .join(Clip, Clip.id == Sketch.clip_id)
        .where(Clip.round_id == round_.id)
    )
    return out


@router.get("", response_model=Page[RoundOut], dependencies=[Reader])
def list_rounds(session: SessionDep, page: Pagination) -> Page[RoundOut]:
    """List query rounds, newest first."""
    query = select(QueryRound).order_by(QueryRound.id.desc())
    return Page(**paginate(session, query, page, lambda r: _out(session, r)))


@router.post("", response_model=RoundOut, status_code=status.HTTP_201_CREATED)
def add_round(
    body: RoundCreate,
    session: SessionDep,
    who: Annotated[Principal, Depends(require(Permission.rounds_write))],
) -> RoundOut:
    """Open a query round."""
    round_ = create_round(
        session,
        objective=body.objective,
        n_clips=body.n_clips,
        model_ids=body.model_ids,
        notes=body.notes,
        created_by=who.user_id,
    )
    session.commit()
    return _out(session, round_)


@router.get("/{round_id}", response_model=RoundOut, dependencies=[Reader])
def read_round(round_id: IdPath, session: SessionDep) -> RoundOut:
    """One query round with its progress."""
    round_ = get_or_404(session, QueryRound, round_id, "query round")
    return _out(session, round_)
