"""Responses for immutable files: long cache lifetimes, ETags, 304s."""

from __future__ import annotations

import hashlib
from pathlib import Path

from fastapi import Request
from fastapi.responses import FileResponse, Response

# Every file the API serves needs a signed-in caller (and many a per-user check), so shared
# caches must never keep one: private, but a year in the caller's own cache.
PRIVATE_IMMUTABLE_CACHE = "private, max-age=31536000, immutable"


def immutable_file(
    request: Request,
    path: Path,
    *,
    etag: str,
    media_type: str,
    filename: str | None = None,
    headers: dict[str, str] | None = None,
) -> Response:
    """Serve a file that never changes at its URL; answers 304 to a matching If-None-Match."""
    quoted = f'"{etag}"'
    all_headers = {
        "Cache-Control": PRIVATE_IMMUTABLE_CACHE,
        "ETag": quoted,
        **(headers or {}),
    }
    presented = request.headers.get("if-none-match", "")
    if quoted in {t.strip() for t in presented.split(",")} or presented.strip() == "*":
        return Response(status_code=304, headers=all_headers)
    return FileResponse(path, media_type=media_type, filename=filename, headers=all_headers)


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes (a validator for files rebuilt on request)."""
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def binary_response(media_type: str, description: str) -> dict:
    """OpenAPI ``responses`` entry for a binary 200 answer."""
    return {
        200: {
            "content": {media_type: {"schema": {"type": "string", "format": "binary"}}},
            "description": description,
        },
        304: {"description": "Not modified (If-None-Match matched the ETag)"},
    }
