"""Raw artifacts by content hash (read-only; researchers, operators, admins)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Request
from fastapi.responses import Response

from backend.api.deps import StoreDep, require
from backend.api.files import binary_response, immutable_file
from backend.core.errors import NotFound
from backend.core.permissions import Permission

router = APIRouter(prefix="/artifacts", tags=["artifacts"])


@router.get(
    "/{digest}",
    response_class=Response,
    responses=binary_response("application/octet-stream", "The artifact's bytes"),
    dependencies=[Depends(require(Permission.artifacts_read))],
)
def read_artifact(
    digest: Annotated[str, Path(pattern="^[0-9a-f]{64}$", description="SHA-256 hex digest")],
    request: Request,
    store: StoreDep,
) -> Response:
    """Download an artifact by its SHA-256 (immutable: cached for a year)."""
    if not store.exists(digest):
        raise NotFound(f"No artifact {digest}.")
    return immutable_file(
        request, store.path_for(digest), etag=digest, media_type="application/octet-stream"
    )
