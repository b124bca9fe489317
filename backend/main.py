"""The FastAPI application factory."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import anyio.to_thread
from fastapi import FastAPI, Request
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from starlette.types import ASGIApp, Message, Receive, Scope, Send

import frontend
from backend import __version__, inference
from backend.api.main import api_router
from backend.api.principal_cache import PrincipalCache
from backend.api_docs import install_api_docs
from backend.artifacts import ArtifactStore
from backend.core.config import Settings, get_settings
from backend.core.db import WalCheckpointer, is_sqlite, make_engine, make_sessionmaker
from backend.core.errors import error_response, install_error_handlers
from backend.core.security import LoginRateLimiter
from backend.deployment import check_store
from backend.group_commit import SketchGroupCommit
from backend.jobs.code_stamp import CodeWatch, package_roots
from backend.pages import error_page
from backend.pages import router as pages_router
from backend.teleop.keeper import start_journal_keeper

log = logging.getLogger("request3d")

FRONTEND_DIR = Path(frontend.__file__).parent


class BodySizeLimitMiddleware:
    """Refuse request bodies over ``max_bytes`` with 413 in the error shape.

    Checks ``Content-Length`` up front and counts the bytes of chunked bodies as they arrive,
    so an oversized body is never read into memory whole.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._reject(scope, receive, send)
            return
        seen = 0
        started = False
        exceeded = False

        async def counting_receive() -> Message:
            nonlocal seen, exceeded
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    exceeded = True
                    raise _BodyTooLarge
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if exceeded:
                return  # FastAPI answers a body it could not read with 400; we answer 413
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except _BodyTooLarge:
            pass
        if exceeded and not started:
            await self._reject(scope, receive, send)

    async def _reject(self, scope: Scope, receive: Receive, send: Send) -> None:
        request = Request(scope, receive)
        response = error_response(
            request,
            413,
            "payload_too_large",
            f"Request body larger than {self.max_bytes} bytes "
            "(REQUEST3D_MAX_BODY_BYTES); send less.",
            {"max_bytes": self.max_bytes},
            {"Connection": "close"},
        )
        await response(scope, receive, send)


class _BodyTooLarge(Exception):
    pass


class RequestIdMiddleware:
    """Give every request an id (``X-Request-ID``), echoed back and written to the audit log.

    Plain ASGI rather than ``BaseHTTPMiddleware``: that one costs about a millisecond per
    request and buffers streamed responses.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        incoming = ""
        for name, value in scope["headers"]:
            if name == b"x-request-id":
                incoming = value.decode("latin-1")
                break
        # Only ids that are safe to echo in a header and to store.
        ok = 0 < len(incoming) <= 64 and incoming.isascii() and incoming.isprintable()
        request_id = incoming if ok else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = request_id
        raw = request_id.encode()

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [(k, v) for k, v in message.get("headers", []) if k != b"x-request-id"]
                message = {**message, "headers": [*headers, (b"x-request-id", raw)]}
            await send(message)

        await self.app(scope, receive, send_with_id)


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """What the app holds beyond a request, closed when the server stops: the teleop
    journal keeper (``backend.teleop.keeper``) stops, and the sketch writer commits and
    answers what is queued, then its thread ends."""
    keeper = start_journal_keeper(app.state)
    try:
        yield
    finally:
        if keeper is not None:
            keeper.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await keeper
        await anyio.to_thread.run_sync(app.state.sketch_writer.close)


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app: API routes, pages, static files, error shape."""
    settings = settings or get_settings()
    app = FastAPI(
        title="request3d",
        version=__version__,
        summary="ReQueST in 3D: safe RL from demonstrations and reward sketches.",
        # operationIds are the handlers' names (`list_models`), not FastAPI's default of name,
        # path and method (`list_models_api_v1_models_get`); tests/backend pins them unique.
        generate_unique_id_function=lambda route: route.name,
        docs_url=None,  # install_api_docs: the same pages without a CDN
        redoc_url=None,
        openapi_url="/openapi.json",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.engine = make_engine(settings.resolved_database_url)
    app.state.sessionmaker = make_sessionmaker(app.state.engine)
    app.state.templates = Jinja2Templates(directory=FRONTEND_DIR / "templates")
    app.state.artifacts = ArtifactStore.from_settings(settings)
    # Refuses a database that belongs to another artifact store (StoreMismatch, issue 26).
    check_store(app.state.sessionmaker, app.state.artifacts)
    app.state.signing_key = settings.signing_key()
    app.state.principals = PrincipalCache(settings.auth_cache_seconds)
    app.state.sketch_writer = SketchGroupCommit(app.state.sessionmaker)
    # Stamped once here; /healthz and the dashboard say when the code on disk has changed
    # since (the worker restarts itself then; this process needs a restart).
    app.state.code_watch = CodeWatch(package_roots(settings.extra_job_kinds), min_interval_s=2.0)
    app.state.login_limiter = LoginRateLimiter(
        app.state.sessionmaker,
        per_user=settings.login_failures_per_user,
        per_ip=settings.login_failures_per_ip,
        per_account=settings.login_failures_per_account,
        window_s=settings.login_window_s,
    )

    install_error_handlers(app, error_page=error_page)
    # Inner to outer: the size limit runs inside the request id, so its 413 carries the id.
    app.add_middleware(BodySizeLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(RequestIdMiddleware)
    app.include_router(api_router)
    install_api_docs(app)
    app.mount("/static", StaticFiles(directory=FRONTEND_DIR / "static"), name="static")
    app.include_router(pages_router)
    return app


def create_served_app() -> FastAPI:
    """The app as ``request3d serve`` runs it: :func:`create_app`, SQLite's WAL checkpoints
    moved off the commit path (:class:`~backend.core.db.WalCheckpointer`), PyTorch's threads
    for the dashboard's learned models capped (``inference_threads``,
    :func:`backend.inference.limit_threads`), and the start-up heap frozen out of the garbage
    collector.

    What is alive once the app is built (modules, FastAPI's routes and models, SQLAlchemy's
    mappers: a few hundred thousand objects) stays alive for the life of the process. Left in
    the collector's oldest generation, every full collection walks all of it: 50-150 ms
    with the event loop stopped, a few times a minute under load, which was the whole p99
    of sketch submissions. ``gc.freeze()`` moves it to a permanent generation that
    collections skip (CPython's advice for long-lived servers); cycles created later are
    collected as before.
    """
    app = create_app()
    if is_sqlite(app.state.settings.resolved_database_url):
        app.state.wal_checkpointer = WalCheckpointer(app.state.engine).start()
    inference.limit_threads(app.state.settings.inference_threads)
    gc.collect()
    gc.freeze()
    return app
