"""The caller's own account."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

from fastapi import APIRouter, Depends, Request
from pydantic import Field
from sqlalchemy import update

from backend.accounts import MIN_PASSWORD_LENGTH, hash_password, verify_password
from backend.api.deps import Principal, SessionDep, credentials_changed, require
from backend.api.routes.auth import client_ip, count_sign_in
from backend.api.schemas import Body, Out, UserOut
from backend.core.errors import ApiError
from backend.core.permissions import ROLE_PERMISSIONS, Permission
from backend.core.security import csrf_token_for
from backend.store.audit import audit
from backend.tables import BrowserSession, User

router = APIRouter(prefix="/me", tags=["me"])


class MeOut(Out):
    """Who you are, what you may do, and (for browser sessions) the CSRF token."""

    user: UserOut
    permissions: list[str]
    via: str
    scopes: list[str]
    csrf_token: str | None


class PasswordBody(Body):
    """A new password (and the current one, if the account has one)."""

    current_password: str | None = Field(None, max_length=1024)
    new_password: str = Field(min_length=MIN_PASSWORD_LENGTH, max_length=1024)


@router.get("", response_model=MeOut)
def read_me(request: Request, who: Annotated[Principal, Depends(require(Permission.me))]) -> MeOut:
    """Your user, role, permissions and CSRF token."""
    assert who.user is not None
    perms = sorted(p.value for p in ROLE_PERMISSIONS[who.user.role] if who.can(p))
    csrf = None
    if who.via == "session" and who.session_token:
        csrf = csrf_token_for(request.app.state.signing_key, who.session_token)
    return MeOut(
        user=UserOut.model_validate(who.user),
        permissions=perms,
        via=who.via,
        scopes=list(who.scopes),
        csrf_token=csrf,
    )


@router.post("/password", response_model=UserOut)
def change_password(
    body: PasswordBody,
    request: Request,
    session: SessionDep,
    who: Annotated[Principal, Depends(require(Permission.account))],
) -> UserOut:
    """Set your password (in a browser session); ends your other browser sessions."""
    assert who.user is not None
    if who.via != "session":
        # A leaked token must not be able to take over the account (or, with the limiter
        # below, lock its owner's address out): passwords change where people sign in.
        raise ApiError(
            "Change your password in a browser session (sign in at /login), not with an API token.",
            status=403,
            code="session_required",
        )
    # Counted like a sign-in, before the password is checked and before this request's own
    # transaction starts (on SQLite the limiter's write would wait for it).
    limiter = request.app.state.login_limiter
    attempt = count_sign_in(limiter, who.user.username, client_ip(request))
    user = session.get(User, who.user_id)
    assert user is not None
    if user.password_hash and not verify_password(user.password_hash, body.current_password or ""):
        raise ApiError(
            "current_password is wrong.", status=403, code="bad_credentials", details=None
        )
    user.password_hash = hash_password(body.new_password)
    keep = who.session_id if who.via == "session" else None
    session.execute(
        update(BrowserSession)
        .where(
            BrowserSession.user_id == user.id,
            BrowserSession.revoked_at.is_(None),
            BrowserSession.id != (keep if keep is not None else -1),
        )
        .values(revoked_at=datetime.now(UTC))
    )
    audit(session, actor_id=user.id, action="user.password", target=f"user:{user.id}")
    session.commit()
    limiter.succeeded(attempt)
    credentials_changed(request)
    return UserOut.model_validate(user)
