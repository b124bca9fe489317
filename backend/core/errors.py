"""The one JSON error shape of the API.

Every error the API returns has this body, whatever raised it::

    {"error": {"status": 404, "code": "not_found", "message": "No clip 7.", "details": null},
     "request_id": "..."}

Browser pages render the same error as HTML: the app passes its page renderer
(``backend.pages.error_page``) to :func:`install_error_handlers`, so this module, below every
layer that serves pages, imports none of them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("request3d")


class ErrorBody(BaseModel):
    """What went wrong."""

    status: int
    code: str
    message: str
    details: Any = None


class ErrorResponse(BaseModel):
    """The JSON body of every API error."""

    error: ErrorBody
    request_id: str | None = None


class ApiError(Exception):
    """An error with a status, a machine-readable code and a message for people."""

    status: int = 400
    code: str = "bad_request"

    def __init__(
        self,
        message: str,
        *,
        status: int | None = None,
        code: str | None = None,
        details: Any = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        if status is not None:
            self.status = status
        if code is not None:
            self.code = code
        self.details = details
        self.headers = headers


class NotFound(ApiError):
    """The resource does not exist (or is not visible to you)."""

    status = 404
    code = "not_found"


class Conflict(ApiError):
    """The request conflicts with the current state."""

    status = 409
    code = "conflict"


class Forbidden(ApiError):
    """You are signed in but your role may not do this."""

    status = 403
    code = "forbidden"


class Unauthorized(ApiError):
    """You are not signed in (or your token is invalid or expired)."""

    status = 401
    code = "unauthorized"


def _code_for(status: int) -> str:
    try:
        return HTTPStatus(status).phrase.lower().replace(" ", "_").replace("-", "_")
    except ValueError:
        return "error"


def error_response(
    request: Request,
    status: int,
    code: str,
    message: str,
    details: Any = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    """Build the error shape as a response."""
    body = ErrorResponse(
        error=ErrorBody(status=status, code=code, message=message, details=details),
        request_id=getattr(request.state, "request_id", None),
    )
    return JSONResponse(body.model_dump(mode="json"), status_code=status, headers=headers)


#: Paths that always answer in the JSON error shape, whatever the client accepts.
MACHINE_PATHS = ("/api/", "/ws/", "/static/", "/artifacts/", "/openapi.json", "/healthz")


ErrorPage = Callable[[Request, int, str, str], Response]
"""Renders an error for a browser: ``(request, status, code, message) -> response``."""


def _browser_page(request: Request) -> bool:
    """A browser asking for a page (not the API)."""
    return "text/html" in request.headers.get("accept", "") and not request.url.path.startswith(
        MACHINE_PATHS
    )


def install_error_handlers(app: FastAPI, *, error_page: ErrorPage | None = None) -> None:
    """Route every exception the app raises through the one error shape.

    With ``error_page``, a browser asking for a page that does not exist gets it as HTML.
    """

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return error_response(request, exc.status, exc.code, exc.message, exc.details, exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        message = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
        if error_page is not None and _browser_page(request):
            # A mistyped address in a browser: the HTML error page.
            return error_page(request, exc.status_code, _code_for(exc.status_code), message)
        return error_response(
            request, exc.status_code, _code_for(exc.status_code), message, None, exc.headers
        )

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        details = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
            for e in exc.errors()
        ]
        first = details[0] if details else {"loc": [], "msg": "invalid request"}
        where = ".".join(str(p) for p in first["loc"])
        return error_response(
            request, 422, "validation_error", f"Invalid request: {where}: {first['msg']}", details
        )

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, exc: Exception) -> JSONResponse:
        request_id = getattr(request.state, "request_id", None)
        log.error("internal error in request %s", request_id, exc_info=exc)
        # Starlette answers unhandled errors outside the other middleware, so the request id
        # header is set here.
        return error_response(
            request,
            500,
            "internal_error",
            "Internal server error; the request id is in the log.",
            headers={"X-Request-ID": request_id} if request_id else None,
        )
