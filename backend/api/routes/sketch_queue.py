"""The sketch queue: contractors take clips one at a time, each under a renewable lease."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends
from fastapi.responses import Response

from backend.api import deps
from backend.api.deps import Principal, SessionDep, SettingsDep, StoreDep, require
from backend.api.routes.clips import ClipOut, clip_out
from backend.api.schemas import IdPath, Out, UtcDatetime
from backend.core.permissions import Permission
from backend.store.sketches import next_assignment, renew_assignment
from backend.tables import Clip, SketchAssignment

router = APIRouter(prefix="/sketch-queue", tags=["sketch queue"])
Sketcher = Annotated[Principal, Depends(require(Permission.sketch))]


class AssignmentOut(Out):
    """Your lease on a clip: sketch it before ``expires_at`` (or renew)."""

    id: int
    clip_id: int
    leased_at: UtcDatetime
    expires_at: UtcDatetime
    renew_url: str
    submit_url: str
    clip: ClipOut


def _out(store: StoreDep, assignment: SketchAssignment, clip: Clip) -> AssignmentOut:
    return AssignmentOut(
        id=assignment.id,
        clip_id=assignment.clip_id,
        leased_at=assignment.leased_at,
        expires_at=assignment.expires_at,
        renew_url=f"/api/v1/sketch-queue/{assignment.id}/renew",
        submit_url=f"/api/v1/clips/{assignment.clip_id}/sketches",
        clip=clip_out(store, clip, with_provenance=False),
    )


@router.get(
    "/next",
    response_model=AssignmentOut,
    responses={204: {"description": "Nothing to sketch right now; ask again later"}},
    # Contractors over their daily hours get no new clip (403 daily_cap_reached).
    dependencies=[Depends(deps.within_daily_cap)],
)
def next_clip(
    session: SessionDep, settings: SettingsDep, store: StoreDep, who: Sketcher
) -> AssignmentOut | Response:
    """Lease your next clip to sketch (or return the lease you hold); 204 when none is left."""
    assert who.user_id is not None
    assignment = next_assignment(
        session,
        contractor_id=who.user_id,
        lease_minutes=settings.sketch_lease_minutes,
        default_wanted=settings.sketches_per_clip,
    )
    if assignment is None:
        session.rollback()
        return Response(status_code=204)
    session.commit()
    clip = session.get(Clip, assignment.clip_id)
    return _out(store, assignment, clip)


@router.post("/{assignment_id}/renew", response_model=AssignmentOut)
def renew_lease(
    assignment_id: IdPath,
    session: SessionDep,
    settings: SettingsDep,
    store: StoreDep,
    who: Sketcher,
) -> AssignmentOut:
    """Extend your lease on a clip by the lease length from now."""
    assert who.user_id is not None
    assignment = renew_assignment(
        session,
        assignment_id=assignment_id,
        contractor_id=who.user_id,
        lease_minutes=settings.sketch_lease_minutes,
    )
    session.commit()
    return _out(store, assignment, session.get(Clip, assignment.clip_id))
