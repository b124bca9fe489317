"""Sketches: submission by contractors, and everyone's sketches for research and review.

``submission`` takes a contractor's sketch of a clip they hold a lease on
(``POST /api/v1/clips/{clip_id}/sketches``, written by ``backend.group_commit`` through
``backend.store.sketches``). ``router`` serves the research side: JSON, CSV and npz exports
and statistics; contractors have no access there, they never see other people's sketches.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, BackgroundTasks, Depends, Header, Request, status
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from pydantic import Field
from sqlalchemy import Select, func, select

from backend.api.deps import Pagination, Principal, SessionDep, StoreDep, require
from backend.api.files import binary_response, file_sha256
from backend.api.schemas import Body, IdListQuery, IdPath, Out, Page, UtcDatetime
from backend.core.errors import NotFound
from backend.core.permissions import Permission
from backend.exports import write_sketches_npz
from backend.group_commit import SketchSubmission
from backend.store.stats import sketch_statistics
from backend.tables import Clip, QueryRound, Sketch

# Mounted beside the clips' routes (the hot path first, see backend.api.main); not under
# ``router``, whose dependency admits only readers of everyone's sketches.
submission = APIRouter(prefix="/clips", tags=["clips"])
IDEMPOTENCY_KEY_PATTERN = r"^[\x21-\x7e]{1,128}$"


router = APIRouter(
    prefix="/sketches",
    tags=["sketches"],
    dependencies=[Depends(require(Permission.sketches_read))],
)
CSV_COLUMNS = [
    "sketch_id",
    "clip_id",
    "round_id",
    "objective",
    "contractor_id",
    "created_at",
    "time_spent_s",
    "frame_index",
    "value",
]
# One row per clip in clips.csv: the provenance JSON once per clip, not on each of a sketch's
# 50 frame rows (it holds the clip's actions and settings: most of the file's size).
CLIP_CSV_COLUMNS = [
    "clip_id",
    "round_id",
    "objective",
    "clip_length",
    "sketches",
    "clip_provenance",
]


class SketchCreate(Body):
    """One value in [-1, 1] per clip frame, and how long drawing took."""

    values: list[Annotated[float, Field(strict=True, ge=-1, le=1, allow_inf_nan=False)]] = Field(
        min_length=1, max_length=50
    )
    time_spent_s: float | None = Field(None, ge=0, le=86_400, allow_inf_nan=False)


class SketchOut(Out):
    """A stored sketch."""

    id: int
    clip_id: int
    contractor_id: int
    values: list[float]
    time_spent_s: float | None
    created_at: UtcDatetime


class ProvenanceOut(Out):
    """Where the sketched clip came from."""

    clip_id: int
    round_id: int | None
    objective: str | None
    clip_length: int
    clip_provenance: dict[str, Any]


class ResearchSketchOut(SketchOut):
    """A sketch with its provenance."""

    provenance: ProvenanceOut


class SketchStats(Out):
    """The paper's sketch statistics (counts and histograms)."""

    sketches: int
    timesteps: int
    counts: dict[str, dict[str, int]]
    histograms: dict[str, dict[str, list[float]]]


def _query(
    round_id: IdListQuery = None,
    clip_id: IdListQuery = None,
    contractor_id: IdListQuery = None,
) -> Select:
    query = (
        select(Sketch, Clip, QueryRound.objective)
        .join(Clip, Clip.id == Sketch.clip_id)
        .outerjoin(QueryRound, QueryRound.id == Clip.round_id)
    )
    if round_id:
        query = query.where(Clip.round_id.in_(round_id))
    if clip_id:
        query = query.where(Sketch.clip_id.in_(clip_id))
    if contractor_id:
        query = query.where(Sketch.contractor_id.in_(contractor_id))
    return query.order_by(Sketch.id)


Filtered = Annotated[Select, Depends(_query)]


def _csv_attachment(
    columns: list[str], batches: Iterable[Iterable[list]], filename: str
) -> StreamingResponse:
    """A CSV download: the header, then each batch of rows as one chunk of the stream."""

    def lines() -> Iterator[str]:
        buf = io.StringIO()
        writer = csv.writer(buf)
        writer.writerow(columns)
        for batch in batches:
            writer.writerows(batch)
            yield buf.getvalue()
            buf.seek(0)
            buf.truncate()
        yield buf.getvalue()

    return StreamingResponse(
        lines(),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


def _out(sketch: Sketch, clip: Clip, objective: str | None) -> ResearchSketchOut:
    return ResearchSketchOut(
        id=sketch.id,
        clip_id=sketch.clip_id,
        contractor_id=sketch.contractor_id,
        values=sketch.values,
        time_spent_s=sketch.time_spent_s,
        created_at=sketch.created_at,
        provenance=ProvenanceOut(
            clip_id=clip.id,
            round_id=clip.round_id,
            objective=objective,
            clip_length=clip.length,
            clip_provenance=clip.provenance,
        ),
    )


@router.get("", response_model=Page[ResearchSketchOut])
def list_sketches(
    session: SessionDep, page: Pagination, query: Filtered
) -> Page[ResearchSketchOut]:
    """List sketches with provenance, oldest first (the JSON export; page through it)."""
    page_rows = session.execute(query.limit(page.limit).offset(page.offset)).all()
    counted = query.with_only_columns(Sketch.id).order_by(None).subquery()
    total = session.scalar(select(func.count()).select_from(counted)) or 0
    return Page(
        items=[_out(s, c, o) for s, c, o in page_rows],
        total=total,
        limit=page.limit,
        offset=page.offset,
    )


@router.get(
    "/export.csv",
    response_class=Response,
    responses=binary_response("text/csv", "One row per sketched frame, with provenance"),
)
def export_csv(session: SessionDep, query: Filtered) -> StreamingResponse:
    """Every matching sketch as CSV, one row per frame (clip provenance: ``clips.csv``)."""
    rows = session.execute(query).all()

    def frame_rows(sketch: Sketch, clip: Clip, objective: str | None) -> Iterator[list]:
        created = _out(sketch, clip, objective).model_dump(mode="json")["created_at"]
        for i, value in enumerate(sketch.values):
            yield [
                sketch.id,
                clip.id,
                clip.round_id if clip.round_id is not None else "",
                objective or "",
                sketch.contractor_id,
                created,
                "" if sketch.time_spent_s is None else sketch.time_spent_s,
                i,
                repr(float(value)),
            ]

    batches = (frame_rows(*row) for row in rows)
    return _csv_attachment(CSV_COLUMNS, batches, "sketches.csv")


@router.get(
    "/clips.csv",
    response_class=Response,
    responses=binary_response("text/csv", "One row per clip of the matching sketches"),
)
def export_clips_csv(session: SessionDep, query: Filtered) -> StreamingResponse:
    """The clips of the matching sketches as CSV, one row each, with their provenance."""
    clips: dict[int, list] = {}
    for _sketch, clip, objective in session.execute(query).all():
        if clip.id in clips:
            clips[clip.id][4] += 1
            continue
        clips[clip.id] = [
            clip.id,
            clip.round_id if clip.round_id is not None else "",
            objective or "",
            clip.length,
            1,
            json.dumps(clip.provenance, sort_keys=True),
        ]

    rows = [clips[clip_id] for clip_id in sorted(clips)]
    return _csv_attachment(CLIP_CSV_COLUMNS, [rows], "clips.csv")


@router.get(
    "/export.npz",
    response_class=Response,
    responses=binary_response("application/octet-stream", "frames, values, sketch_ids"),
)
def export_npz(
    request: Request,
    session: SessionDep,
    store: StoreDep,
    query: Filtered,
    background: BackgroundTasks,
) -> Response:
    """Every matching sketched timestep with its frame, for reward-model training."""
    rows = [(s, c) for s, c, _ in session.execute(query).all()]
    (store.root / "tmp").mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix="sketches-", suffix=".npz", dir=store.root / "tmp")
    os.close(fd)
    path = Path(name)
    write_sketches_npz(store, rows, path)
    background.add_task(path.unlink, missing_ok=True)
    # Rebuilt per request (new sketches arrive), so the validator is the content's hash, not
    # the temporary file's time: the same sketches give the same ETag, and a 304.
    headers = {"ETag": f'"{file_sha256(path)}"', "Cache-Control": "private, no-cache"}
    if request.headers.get("if-none-match", "") in (headers["ETag"], "*"):
        return Response(status_code=304, headers=headers, background=background)
    return FileResponse(
        path,
        media_type="application/octet-stream",
        filename="sketches.npz",
        headers=headers,
        background=background,
    )


@router.get("/stats", response_model=SketchStats)
def sketch_stats(session: SessionDep, query: Filtered) -> SketchStats:
    """Counts and histograms of sketch values (paper appendix, "Sketch statistics")."""
    values = session.scalars(query.with_only_columns(Sketch.values)).all()
    return SketchStats(**sketch_statistics(values))


@router.get("/{sketch_id}", response_model=ResearchSketchOut)
def read_sketch(sketch_id: IdPath, session: SessionDep) -> ResearchSketchOut:
    """One sketch with its provenance."""
    row = session.execute(_query(clip_id=None).where(Sketch.id == sketch_id)).first()
    if row is None:
        raise NotFound(f"No sketch {sketch_id}.")
    return _out(*row)


@submission.post(
    "/{clip_id}/sketches",
    response_model=SketchOut,
    status_code=status.HTTP_201_CREATED,
    responses={200: {"model": SketchOut, "description": "A retry: the sketch stored before"}},
)
async def submit_sketch(
    clip_id: IdPath,
    body: SketchCreate,
    request: Request,
    who: Annotated[Principal, Depends(require(Permission.sketch))],
    idempotency_key: Annotated[
        str,
        Header(
            alias="Idempotency-Key",
            pattern=IDEMPOTENCY_KEY_PATTERN,
            description="A key you choose per sketch (e.g. a UUID); retry with the same one.",
        ),
    ],
) -> Any:
    """Submit a sketch of a clip you hold a lease on; answers only after it is committed."""
    assert who.user_id is not None
    submission = SketchSubmission(
        contractor_id=who.user_id,
        clip_id=clip_id,
        values=body.values,
        time_spent_s=body.time_spent_s,
        idempotency_key=idempotency_key,
    )
    # The group commit checks and writes it in its one writer thread and answers only once
    # it is committed (several sketches share one fsync); no worker thread waits meanwhile.
    sketch, created = await request.app.state.sketch_writer.submit(
        submission, request_id=getattr(request.state, "request_id", None)
    )
    out = SketchOut.model_validate(sketch).model_dump(mode="json")
    return JSONResponse(out, status_code=201 if created else 200)
