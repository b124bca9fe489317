"""Clips to sketch: metadata, sprite sheet and H.264 video (sketches are submitted through
``backend.api.routes.sketches``).

Contractors see only clips they hold (or held) a lease on; operators, researchers and
admins see every clip. The provenance of a clip (which model, which objective) is hidden
from contractors so it cannot bias their sketch.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from sqlalchemy import select

from backend import media
from backend.api.deps import Pagination, Principal, SessionDep, StoreDep, paginate, require
from backend.api.files import binary_response, immutable_file
from backend.api.schemas import IdPath, IdQuery, Out, Page, UtcDatetime
from backend.artifacts import ArtifactStore
from backend.core.errors import NotFound
from backend.core.permissions import Permission
from backend.tables import Clip, SketchAssignment

router = APIRouter(prefix="/clips", tags=["clips"])
ClipViewer = Annotated[Principal, Depends(require(Permission.clips_read, Permission.sketch))]


class SpriteInfo(Out):
    """How to cut the sprite sheet: frame i is at column i % columns, row i // columns."""

    url: str
    frames: int
    columns: int
    rows: int
    frame_width: int
    frame_height: int


class ClipOut(Out):
    """A clip and where its media are."""

    id: int
    round_id: int | None
    length: int
    created_at: UtcDatetime
    provenance: dict[str, Any] | None = None
    sprite: SpriteInfo
    video_url: str


@lru_cache(maxsize=4096)
def _frame_size(store_root: str, frames_artifact: str) -> tuple[int, int]:
    shape = ArtifactStore(store_root).frames_shape(frames_artifact)
    return shape[2], shape[1]


def clip_out(store: ArtifactStore, clip: Clip, *, with_provenance: bool) -> ClipOut:
    """The JSON of a clip."""
    width, height = _frame_size(str(store.root), clip.frames_artifact)
    layout = media.sprite_layout(clip.length, width, height)
    base = f"/api/v1/clips/{clip.id}"
    return ClipOut(
        id=clip.id,
        round_id=clip.round_id,
        length=clip.length,
        created_at=clip.created_at,
        provenance=clip.provenance if with_provenance else None,
        sprite=SpriteInfo(
            url=f"{base}/sprite",
            frames=layout.frames,
            columns=layout.columns,
            rows=layout.rows,
            frame_width=layout.frame_width,
            frame_height=layout.frame_height,
        ),
        video_url=f"{base}/video.mp4",
    )


def visible_clip(session: SessionDep, who: Principal, clip_id: IdPath) -> Clip:
    """The clip if the caller may see it (contractors: only clips leased to them)."""
    clip = session.get(Clip, clip_id)
    if clip is not None and not who.can(Permission.clips_read):
        leased = session.scalar(
            select(SketchAssignment.id).where(
                SketchAssignment.clip_id == clip_id,
                SketchAssignment.contractor_id == who.user_id,
            )
        )
        if leased is None:
            clip = None
    if clip is None:
        raise NotFound(f"No clip {clip_id} (or it is not assigned to you).")
    return clip


@router.get(
    "",
    response_model=Page[ClipOut],
    dependencies=[Depends(require(Permission.clips_read))],
)
def list_clips(
    session: SessionDep,
    store: StoreDep,
    page: Pagination,
    round_id: IdQuery = None,
) -> Page[ClipOut]:
    """List clips, oldest first."""
    query = select(Clip)
    if round_id is not None:
        query = query.where(Clip.round_id == round_id)
    query = query.order_by(Clip.id)
    convert = lambda c: clip_out(store, c, with_provenance=True)  # noqa: E731
    return Page(**paginate(session, query, page, convert))


@router.get("/{clip_id}", response_model=ClipOut)
def read_clip(clip_id: IdPath, session: SessionDep, store: StoreDep, who: ClipViewer) -> ClipOut:
    """One clip with its sprite layout and media URLs."""
    clip = visible_clip(session, who, clip_id)
    return clip_out(store, clip, with_provenance=who.can(Permission.clips_read))


@router.get(
    "/{clip_id}/sprite",
    response_class=Response,
    responses=binary_response("image/png", "PNG sprite sheet, frames in rows of 10"),
)
def clip_sprite(
    clip_id: IdPath, request: Request, session: SessionDep, store: StoreDep, who: ClipViewer
) -> Response:
    """The clip's frames as one PNG sprite sheet (X-Sprite-* headers give the grid)."""
    clip = visible_clip(session, who, clip_id)
    info = clip_out(store, clip, with_provenance=False).sprite
    path = media.sprite_path(store, clip.frames_artifact)
    return immutable_file(
        request,
        path,
        etag=path.name,
        media_type="image/png",
        headers={
            "X-Frame-Count": str(info.frames),
            "X-Sprite-Columns": str(info.columns),
            "X-Sprite-Rows": str(info.rows),
            "X-Frame-Width": str(info.frame_width),
            "X-Frame-Height": str(info.frame_height),
        },
    )


@router.get(
    "/{clip_id}/video.mp4",
    response_class=Response,
    responses=binary_response("video/mp4", "H.264 yuv420p MP4 with +faststart"),
)
def clip_video(
    clip_id: IdPath, request: Request, session: SessionDep, store: StoreDep, who: ClipViewer
) -> Response:
    """The clip as an H.264 MP4 (plays in browsers; use the sprite for exact frames)."""
    clip = visible_clip(session, who, clip_id)
    path = media.video_path(store, clip.frames_artifact)
    return immutable_file(request, path, etag=path.name, media_type="video/mp4")
