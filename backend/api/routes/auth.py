"""Sign in and out of the browser session."""

from __future__ import annotations

import logging
from typing import Annotated

from argon2 import PasswordHasher
from fastapi import APIRouter, Depends, Request, Response
from pydantic import Field

from backend.accounts import verify_password
from backend.api.deps import (
    Principal,
    SessionDep,
    SettingsDep,
    active_user_by_username,
    credentials_changed,
    require,
)
from backend.api.schemas import Body, UserOut
from backend.core.errors import ApiError, Unauthorized
from backend.core.permissions import Permission
from backend.core.security import (
    SESSION_COOKIE,
    LoginAttemptRecord,
    LoginRateLimiter,
    LoginThrottled,
    consume_login_link,
    create_session,
    csrf_token_for,
    revoke_session,
)
from backend.store.audit import audit
from backend.tables import User

log = logging.getLogger("request3d.auth")
router = APIRouter(prefix="/auth", tags=["auth"])

# Verified against when the username does not exist, so both cases take as long.
_DUMMY_HASH = PasswordHasher().hash("not-a-real-password")


class LoginBody(Body):
    """Username and password."""

    username: str = Field(min_length=1, max_length=64)
    password: str = Field(min_length=1, max_length=1024)


class LoginLinkBody(Body):
    """The token of a one-time login link (``/login?once=<token>``)."""

    token: str = Field(min_length=1, max_length=256)


class LoginResult(Body):
    """The signed-in user and the CSRF token to send as ``X-CSRF-Token``."""

    user: UserOut
    csrf_token: str


class LogoutResult(Body):
    """The session is over."""

    ok: bool = True


def client_ip(request: Request) -> str:
    """The client address sign-in attempts are counted under."""
    return request.client.host if request.client else "unknown"


def _too_many(retry_after: float) -> ApiError:
    seconds = max(1, int(retry_after + 0.999))
    return ApiError(
        f"Too many failed password checks; try again in {seconds} s.",
        status=429,
        code="too_many_requests",
        details={"retry_after_s": seconds},
        headers={"Retry-After": str(seconds)},
    )


def count_sign_in(limiter: LoginRateLimiter, username: str, ip: str) -> LoginAttemptRecord:
    """Count a sign-in attempt (or a password check elsewhere: ``POST /me/password``), or
    answer 429 when there were too many."""
    try:
        return limiter.attempt(username, ip)
    except LoginThrottled as exc:
        raise _too_many(exc.retry_after) from None


def _start_session(
    request: Request,
    response: Response,
    session: SessionDep,
    settings: SettingsDep,
    user: User,
    attempt: LoginAttemptRecord,
) -> LoginResult:
    """Sign ``user`` in (``attempt``, the counted sign-in, succeeded): a new session, its
    cookie and CSRF token."""
    _, token = create_session(
        session, user=user, hours=settings.session_hours, ip=client_ip(request)
    )
    audit(session, actor_id=user.id, action="auth.login", target=f"user:{user.id}")
    session.commit()
    response.set_cookie(
        SESSION_COOKIE,
        token,
        max_age=int(settings.session_hours * 3600),
        httponly=True,
        samesite="lax",
        secure=settings.resolved_public_url.startswith("https://"),
        path="/",
    )
    csrf = csrf_token_for(request.app.state.signing_key, token)
    # After the session's commit: the limiter writes in a transaction of its own, and on
    # SQLite a second write transaction would wait for this request's.
    request.app.state.login_limiter.succeeded(attempt)
    return LoginResult(user=UserOut.model_validate(user), csrf_token=csrf)


@router.post("/login", response_model=LoginResult)
def login(
    body: LoginBody,
    request: Request,
    response: Response,
    session: SessionDep,
    settings: SettingsDep,
    _: Annotated[Principal, Depends(require(Permission.public))],
) -> LoginResult:
    """Sign in with username and password; sets the session cookie, returns the CSRF token."""
    limiter = request.app.state.login_limiter
    ip = client_ip(request)
    attempt = count_sign_in(limiter, body.username, ip)
    user = active_user_by_username(session, body.username)
    ok = verify_password(user.password_hash if user else _DUMMY_HASH, body.password)
    if not ok or user is None or not user.is_active:
        log.warning("failed sign-in for %r from %s", body.username, ip)
        raise Unauthorized("Wrong username or password.", code="bad_credentials")
    return _start_session(request, response, session, settings, user, attempt)


@router.post("/login-link", response_model=LoginResult)
def login_with_link(
    body: LoginLinkBody,
    request: Request,
    response: Response,
    session: SessionDep,
    settings: SettingsDep,
    _: Annotated[Principal, Depends(require(Permission.public))],
) -> LoginResult:
    """Sign in with a one-time login link's token (it works once)."""
    limiter = request.app.state.login_limiter
    ip = client_ip(request)
    attempt = count_sign_in(limiter, "(login-link)", ip)
    user = consume_login_link(session, body.token)
    if user is None:
        session.rollback()
        raise Unauthorized(
            "This login link is invalid, expired or used already; ask an admin for a new one.",
            code="bad_login_link",
        )
    return _start_session(request, response, session, settings, user, attempt)


@router.post("/logout", response_model=LogoutResult)
def logout(
    request: Request,
    response: Response,
    session: SessionDep,
    who: Annotated[Principal, Depends(require(Permission.me))],
) -> LogoutResult:
    """End this browser session (the cookie stops working everywhere at once)."""
    if who.via == "session" and who.session_token:
        user_id = revoke_session(session, who.session_token)
        audit(session, actor_id=user_id, action="auth.logout", target=f"user:{user_id}")
        session.commit()
        credentials_changed(request)
    response.delete_cookie(SESSION_COOKIE, path="/")
    return LogoutResult()
