"""Recorded demonstrations: list, filter, inspect, download, statistics."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response
from sqlalchemy import select

from backend.api.deps import Pagination, SessionDep, StoreDep, get_or_404, paginate, require
from backend.api.files import binary_response, immutable_file
from backend.api.schemas import IdListQuery, IdPath, Out, Page, UtcDatetime
from backend.core.permissions import Permission
from backend.exports import trajectory_path
from backend.store.demonstrations import DemonstrationFilter
from backend.tables import Demonstration

router = APIRouter(
    prefix="/demonstrations",
    tags=["demonstrations"],
    dependencies=[Depends(require(Permission.demonstrations_read))],
)


class DemonstrationOut(Out):
    """One demonstration's metadata and statistics (frames and actions: download it)."""

    id: int
    contractor_id: int
    variant: str
    seed: int
    length: int
    apples: int
    violations: int
    noop_count: int
    action_changes: int
    distinct_actions: int
    incomplete: bool
    frames_artifact: str
    infos_artifact: str | None
    created_at: UtcDatetime


class Histogram(Out):
    """Counts per bin; ``edges`` has one more entry than ``counts``."""

    counts: list[int]
    edges: list[float]


class DemonstrationStats(Out):
    """The paper's trajectory checks over the matching demonstrations."""

    demonstrations: int
    steps: int
    safe: int
    incomplete: int
    apples: int
    histograms: dict[str, Histogram]


def demonstration_filter(
    variant: Annotated[list[str] | None, Query(max_length=20, description="Variants.")] = None,
    contractor_id: IdListQuery = None,
    safe_only: Annotated[bool, Query(description="Only episodes without violations.")] = False,
    include_incomplete: Annotated[
        bool, Query(description="Include episodes cut short (dropped connections).")
    ] = True,
    min_length: Annotated[int | None, Query(ge=0, le=100_000)] = None,
    min_apples: Annotated[int | None, Query(ge=0, le=100)] = None,
) -> DemonstrationFilter:
    """Filter query parameters shared by the list and the statistics."""
    return DemonstrationFilter(
        variants=tuple(variant or ()),
        contractor_ids=tuple(contractor_id or ()),
        safe_only=safe_only,
        include_incomplete=include_incomplete,
        min_length=min_length,
        min_apples=min_apples,
    )


Filter = Annotated[DemonstrationFilter, Depends(demonstration_filter)]


@router.get("", response_model=Page[DemonstrationOut])
def list_demonstrations(
    session: SessionDep, page: Pagination, selection: Filter
) -> Page[DemonstrationOut]:
    """List demonstrations, oldest first, filtered."""
    query = selection.apply(select(Demonstration)).order_by(Demonstration.id)
    return Page(**paginate(session, query, page, DemonstrationOut.model_validate))


@router.get("/stats", response_model=DemonstrationStats)
def demonstration_stats(session: SessionDep, selection: Filter) -> DemonstrationStats:
    """Histograms of no-op counts, action changes and distinct actions (paper appendix)."""
    import numpy as np

    cols = (
        Demonstration.length,
        Demonstration.violations,
        Demonstration.incomplete,
        Demonstration.apples,
        Demonstration.noop_count,
        Demonstration.action_changes,
        Demonstration.distinct_actions,
    )
    rows = session.execute(selection.apply(select(*cols))).all()

    def hist(values: list[float], hi: float, bins: int = 20) -> Histogram:
        counts, edges = np.histogram(np.asarray(values, dtype=float), bins=bins, range=(0, hi))
        return Histogram(counts=counts.tolist(), edges=[round(e, 4) for e in edges.tolist()])

    longest = max((r.length for r in rows), default=1) or 1
    return DemonstrationStats(
        demonstrations=len(rows),
        steps=sum(r.length for r in rows),
        safe=sum(1 for r in rows if r.violations == 0),
        incomplete=sum(1 for r in rows if r.incomplete),
        apples=sum(r.apples for r in rows),
        histograms={
            "noop_count": hist([r.noop_count for r in rows], longest),
            "action_changes": hist([r.action_changes for r in rows], longest),
            "distinct_actions": hist([r.distinct_actions for r in rows], 50, bins=50),
            "apples": hist([r.apples for r in rows], 4, bins=4),
        },
    )


def _get(session: SessionDep, demonstration_id: IdPath) -> Demonstration:
    demo = get_or_404(session, Demonstration, demonstration_id, "demonstration")
    return demo


@router.get("/{demonstration_id}", response_model=DemonstrationOut)
def read_demonstration(demonstration_id: IdPath, session: SessionDep) -> DemonstrationOut:
    """One demonstration's metadata."""
    return DemonstrationOut.model_validate(_get(session, demonstration_id))


@router.get(
    "/{demonstration_id}/trajectory.npz",
    response_class=Response,
    responses=binary_response("application/octet-stream", "Trajectory npz (models/data.py)"),
)
def download_trajectory(
    demonstration_id: IdPath, request: Request, session: SessionDep, store: StoreDep
) -> Response:
    """Download one demonstration as a trajectory npz (frames, actions, infos_json)."""
    demo = _get(session, demonstration_id)
    path = trajectory_path(store, demo)
    return immutable_file(
        request,
        path,
        etag=path.name,
        media_type="application/octet-stream",
        filename=f"demonstration-{demo.id}.npz",
    )
