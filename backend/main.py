"""The FastAPI application factory."""

from __future__ import annotations

import logging
import uuid
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from starlette.middleware.base import BaseHTTPMiddleware, RequestResponseEndpoint
from starlette.responses import Response

import frontend
from backend import __version__
from backend.api.main import api_router
from backend.core.config import Settings, get_settings
from backend.core.db import make_engine, make_sessionmaker
from backend.core.errors import install_error_handlers

log = logging.getLogger("request3d")

FRONTEND_DIR = Path(frontend.__file__).parent


class RequestIdMiddleware(BaseHTTPMiddleware):
    """Give every request an id (``X-Request-ID``), echoed back and written to the audit log."""

    async def dispatch(self, request: Request, call_next: RequestResponseEndpoint) -> Response:
        incoming = request.headers.get("x-request-id", "")
        request_id = incoming if 0 < len(incoming) <= 64 else uuid.uuid4().hex
        request.state.request_id = request_id
        response = await call_next(request)
        response.headers["X-Request-ID"] = request_id
        return response


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app: API routes, pages, static files, error shape."""
    settings = settings or get_settings()
    app = FastAPI(
        title="request3d",
        version=__version__,
        summary="ReQueST in 3D: safe RL from demonstrations and reward sketches.",
        docs_url="/docs",
        redoc_url="/redoc",
        openapi_url="/openapi.json",
    )
    app.state.settings = settings
    app.state.engine = make_engine(settings.resolved_database_url)
    app.state.sessionmaker = make_sessionmaker(app.state.engine)
    app.state.templates = Jinja2Templates(directory=FRONTEND_DIR / "templates")

    install_error_handlers(app)
    app.add_middleware(RequestIdMiddleware)
    app.include_router(api_router)
    app.mount("/static", StaticFiles(directory=FRONTEND_DIR / "static"), name="static")

    from backend.pages import router as pages_router

    app.include_router(pages_router)
    return app
