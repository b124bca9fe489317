"""Dependencies shared by the routes: the database session, settings, the caller.

Every route declares the permission it needs::

    @router.get("/things")
    def list_things(session: SessionDep, who: Annotated[Principal, Depends(require(P.x))]):
        ...

or, when the handler does not need the caller, ``dependencies=[Depends(require(P.x))]``.
``require`` authenticates (bearer token first, then the session cookie), checks the CSRF
token on state-changing cookie requests, and checks the permission table
(``backend.core.permissions``). It works for WebSocket routes too (no CSRF there: check
``Origin`` instead, see :func:`origin_allowed`).
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from functools import partial
from typing import Annotated, Literal, TypeVar

import anyio.to_thread
from fastapi import Depends, Query, Request
from pydantic import BaseModel
from sqlalchemy import Select, bindparam, func, select, update
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from backend import welfare
from backend.accounts import token_live
from backend.api.principal_cache import PrincipalCache
from backend.artifacts import ArtifactStore
from backend.core.config import Settings
from backend.core.db import READ_ONLY
from backend.core.errors import Forbidden, NotFound, Unauthorized
from backend.core.permissions import Permission, role_allows, token_allows
from backend.core.security import (
    CSRF_HEADER,
    SAFE_METHODS,
    SESSION_COOKIE,
    csrf_valid,
    find_session,
    secret_hash,
)
from backend.tables import ApiToken, Role, User

T = TypeVar("T")

TOKEN_TOUCH_INTERVAL = timedelta(minutes=5)
MAX_PAGE_SIZE = 500


# The cheap dependencies are ``async`` so that FastAPI calls them on the event loop instead
# of sending each through the thread pool (a thread hop per dependency per request).


async def get_settings_dep(conn: HTTPConnection) -> Settings:
    """The app's settings."""
    return conn.app.state.settings


async def get_store(conn: HTTPConnection) -> ArtifactStore:
    """The app's artifact store."""
    return conn.app.state.artifacts


async def get_db(request: Request) -> AsyncIterator[Session]:
    """A database session for one request; commit explicitly before answering.

    Creating a session does no I/O (it connects at the first query, in the handler's
    thread). The request id rides along in ``session.info`` so audit entries get it.
    """
    session = request.app.state.sessionmaker()
    session.info["request_id"] = getattr(request.state, "request_id", None)
    try:
        yield session
    finally:
        # Usually a no-op (handlers commit); otherwise a rollback and the connection back to
        # the pool, done in a thread so a slow database never blocks the event loop.
        if session.in_transaction():
            await anyio.to_thread.run_sync(session.close)
        else:
            session.close()


SessionDep = Annotated[Session, Depends(get_db)]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
StoreDep = Annotated[ArtifactStore, Depends(get_store)]


@dataclass
class Principal:
    """Who is calling, and how they proved it."""

    user: User | None
    via: Literal["anonymous", "session", "token"] = "anonymous"
    scopes: tuple[str, ...] = ()
    token_id: int | None = None
    session_id: int | None = None
    session_token: str | None = field(default=None, repr=False)

    @property
    def user_id(self) -> int | None:
        """The caller's user id (None when anonymous)."""
        return self.user.id if self.user else None

    @property
    def role(self) -> Role | None:
        """The caller's role (None when anonymous)."""
        return self.user.role if self.user else None

    def can(self, permission: Permission) -> bool:
        """True if the caller has the permission (role, and token scopes for tokens)."""
        if permission == Permission.public:
            return True
        if self.user is None:
            return False
        if self.via == "token":
            return token_allows(self.user.role, self.scopes, permission)
        return role_allows(self.user.role, permission)


class _AuthFailure(Exception):
    pass


# Built once: every token-authenticated request runs it.
_TOKEN_AND_USER = (
    select(ApiToken, User)
    .join(User, User.id == ApiToken.user_id)
    .where(ApiToken.token_hash == bindparam("token_hash"))
)


def _bearer(conn: HTTPConnection) -> str | None:
    header = conn.headers.get("authorization", "")
    scheme, _, value = header.partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        return value.strip()
    return None


def _cache_key(conn: HTTPConnection) -> str | None:
    """The principal cache's key for this request's credential (None: no credential)."""
    bearer = _bearer(conn)
    if bearer is not None:
        return "token:" + secret_hash(bearer)
    cookie = conn.cookies.get(SESSION_COOKIE)
    return "session:" + secret_hash(cookie) if cookie else None


def _authenticate(conn: HTTPConnection) -> Principal:
    bearer = _bearer(conn)
    cookie = conn.cookies.get(SESSION_COOKIE)
    if bearer is None and not cookie:
        return Principal(user=None)
    factory = conn.app.state.sessionmaker
    expires_at: datetime | None
    with factory() as db:
        db.connection(execution_options=READ_ONLY)
        if bearer is not None:
            found = db.execute(_TOKEN_AND_USER, {"token_hash": secret_hash(bearer)}).first()
            token, user = found if found is not None else (None, None)
            if token is None or not token_live(token) or not user.is_active:
                raise _AuthFailure("The bearer token is invalid, expired or revoked.")
            principal = Principal(
                user=user, via="token", scopes=tuple(token.scopes), token_id=token.id
            )
            touch = _needs_touch(token.last_used_at)
            expires_at = token.expires_at
        else:
            found = find_session(db, cookie)
            if found is None:
                raise _AuthFailure("Your session has ended; sign in again.")
            row, user = found
            principal = Principal(user=user, via="session", session_id=row.id, session_token=cookie)
            touch = False
            expires_at = row.expires_at
        db.expunge_all()
    if touch:
        # Throttled so a busy token costs one write per interval, not one per request.
        with factory() as db, db.begin():
            db.execute(
                update(ApiToken)
                .where(ApiToken.id == principal.token_id)
                .values(last_used_at=datetime.now(UTC))
            )
    key = _cache_key(conn)
    if key is not None:
        principals(conn).put(key, principal, expires_at=expires_at)
    return principal


def principals(conn: HTTPConnection) -> PrincipalCache[Principal]:
    """The app's cache of recently checked credentials."""
    return conn.app.state.principals


def credentials_changed(conn: HTTPConnection) -> None:
    """Call after committing a change to tokens, sessions or users: this process then
    checks every credential against the database again (other processes within
    ``auth_cache_seconds``)."""
    principals(conn).clear()


def _needs_touch(last_used_at: datetime | None) -> bool:
    if last_used_at is None:
        return True
    return datetime.now(UTC) - last_used_at > TOKEN_TOUCH_INTERVAL


def authenticate(conn: HTTPConnection, *, strict: bool = True) -> Principal:
    """The caller of this request (cached per request, and per credential for
    ``auth_cache_seconds``: see :mod:`backend.api.principal_cache`).

    With ``strict``, a presented but invalid credential is a 401 and a cookie-authenticated
    state-changing HTTP request without the right ``X-CSRF-Token`` is a 403; without it,
    both make the caller anonymous (used by public routes such as login).
    """
    principal = _known(conn)
    if principal is None:
        try:
            principal = _authenticate(conn)
        except _AuthFailure as exc:
            if strict:
                raise Unauthorized(str(exc), headers={"WWW-Authenticate": "Bearer"}) from exc
            return Principal(user=None)
        conn.state.principal = principal
    return _csrf_checked(conn, principal, strict)


async def authenticate_async(conn: HTTPConnection, *, strict: bool = True) -> Principal:
    """:func:`authenticate` from the event loop: no thread hop when the credential is
    known (cached or absent), the database query in a worker thread otherwise."""
    principal = _known(conn)
    if principal is None:
        return await anyio.to_thread.run_sync(partial(authenticate, conn, strict=strict))
    return _csrf_checked(conn, principal, strict)


def _known(conn: HTTPConnection) -> Principal | None:
    """The caller without a database query, if possible: already authenticated in this
    request, anonymous (no credential), or a credential checked recently."""
    cached = getattr(conn.state, "principal", None)
    if cached is not None:
        return cached
    key = _cache_key(conn)
    principal = Principal(user=None) if key is None else principals(conn).get(key)
    if principal is not None:
        conn.state.principal = principal
    return principal


def _csrf_checked(conn: HTTPConnection, principal: Principal, strict: bool) -> Principal:
    method = conn.scope.get("method")
    if principal.via == "session" and method is not None and method not in SAFE_METHODS:
        key = conn.app.state.signing_key
        if not csrf_valid(key, principal.session_token or "", conn.headers.get(CSRF_HEADER)):
            if strict:
                raise Forbidden(
                    f"Missing or wrong {CSRF_HEADER} header: send the csrf_token from login "
                    "(or GET /api/v1/me) with every state-changing request.",
                    code="csrf_failed",
                )
            return Principal(user=None)
    return principal


def require(*permissions: Permission) -> Callable[[HTTPConnection], Awaitable[Principal]]:
    """A dependency that lets the request through with any one of ``permissions``.

    Returns the :class:`Principal`. ``Permission.public`` admits everyone (anonymous
    included) and never fails on a bad credential. Several permissions mean any of them
    (e.g. clip media: ``clips:read`` for everyone's clips, ``sketch`` for one's own leases;
    the handler narrows what the latter sees).
    """
    if not permissions:
        raise TypeError("require() needs at least one Permission")

    async def dependency(conn: HTTPConnection) -> Principal:
        if Permission.public in permissions:
            return await authenticate_async(conn, strict=False)
        principal = await authenticate_async(conn)
        if principal.user is None:
            raise Unauthorized(
                "Sign in (POST /api/v1/auth/login) or send Authorization: Bearer <token>.",
                headers={"WWW-Authenticate": "Bearer"},
            )
        if not any(principal.can(p) for p in permissions):
            needs = " or ".join(repr(p.value) for p in permissions)
            # Blame what is missing: the role when no scope could help, else the token's scopes.
            by_role = any(role_allows(principal.role, p) for p in permissions)
            if principal.via == "token" and by_role:
                scopes = ", ".join(principal.scopes)
                message = f"Your token's scopes ({scopes}) do not allow {needs}."
            else:
                message = f"Your role ({principal.role}) does not allow {needs}."
            raise Forbidden(message, details={"needs": [p.value for p in permissions]})
        return principal

    # Read by the role x route matrix test (tests/backend/core/test_permissions.py).
    dependency.permissions = permissions  # type: ignore[attr-defined]
    dependency.__name__ = "require_" + "_or_".join(p.name for p in permissions)
    return dependency


def declares(*permissions: Permission) -> Callable[[], Awaitable[None]]:
    """A dependency that only *declares* the permission a route checks by itself.

    For routes that must answer a denial their own way (a WebSocket handshake that sends a
    denial response, say) and call :func:`authenticate` and ``Principal.can`` in the
    handler. The role x route matrix test reads the declaration like ``require``'s.
    """
    if not permissions:
        raise TypeError("declares() needs at least one Permission")

    async def dependency() -> None:
        return None

    dependency.permissions = permissions  # type: ignore[attr-defined]
    dependency.__name__ = "declares_" + "_or_".join(p.name for p in permissions)
    return dependency


def within_daily_cap(request: Request, session: SessionDep, settings: SettingsDep) -> None:
    """Dependency for routes that hand out new work: refuse contractors over their daily
    cap (:func:`backend.welfare.check_daily_cap`).

    It reads the caller ``require(...)`` authenticates (cached per request) and declares no
    permission itself, so the route's own ``require`` stays what the permission matrix sees.
    """
    who = authenticate(request)
    if who.user is not None and who.user.role == Role.contractor:
        welfare.check_daily_cap(session, settings, user_id=who.user.id)


class PageParams(BaseModel):
    """limit/offset pagination of a list."""

    limit: int
    offset: int


def page_params(
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE_SIZE, description="Items per page.")] = 50,
    offset: Annotated[int, Query(ge=0, le=2**31, description="Items to skip.")] = 0,
) -> PageParams:
    """Pagination query parameters (``limit`` at most 500)."""
    return PageParams(limit=limit, offset=offset)


Pagination = Annotated[PageParams, Depends(page_params)]


def origin_allowed(conn: HTTPConnection) -> bool:
    """True if the request's ``Origin`` (if any) is public_url or in allowed_origins.

    Browsers send cookies on WebSocket handshakes from any site, so cookie-authenticated
    WebSockets must check this (cross-site WebSocket hijacking).
    """
    origin = conn.headers.get("origin")
    if origin is None:
        return True  # not a browser
    settings: Settings = conn.app.state.settings
    allowed = {settings.resolved_public_url.rstrip("/"), *settings.allowed_origins}
    return origin.rstrip("/") in {a.rstrip("/") for a in allowed}


def current_user(principal: Annotated[Principal, Depends(require(Permission.me))]) -> User:
    """The signed-in user (any role)."""
    assert principal.user is not None
    return principal.user


CurrentUser = Annotated[User, Depends(current_user)]
"""The signed-in user, any role (declares ``Permission.me``)."""


def active_user_by_username(session: Session, username: str) -> User | None:
    """The user with this username (case-sensitive), active or not."""
    return session.scalar(select(User).where(User.username == username))


def get_or_404(session: Session, table: type[T], row_id: int, what: str) -> T:
    """The row of ``table`` with this primary key, or 404 ``No <what> <id>.``"""
    row = session.get(table, row_id)
    if row is None:
        raise NotFound(f"No {what} {row_id}.")
    return row


def paginate(session: Session, query: Select, page: PageParams, convert: Callable) -> dict:
    """Run ``query`` for one page; returns the fields of a ``Page`` (items, total, ...)."""
    total = session.scalar(select(func.count()).select_from(query.order_by(None).subquery()))
    rows = session.scalars(query.limit(page.limit).offset(page.offset))
    return {
        "items": [convert(r) for r in rows],
        "total": total or 0,
        "limit": page.limit,
        "offset": page.offset,
    }
