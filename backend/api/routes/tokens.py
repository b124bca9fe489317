"""API tokens of the caller: create (shown once), list, revoke."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

from fastapi import APIRouter, Depends, Request, status
from pydantic import Field
from sqlalchemy import select

from backend.accounts import SCOPES, AccountError, ScopeNotAllowed, check_grantable, create_token
from backend.api.deps import (
    Pagination,
    Principal,
    SessionDep,
    credentials_changed,
    paginate,
    require,
)
from backend.api.schemas import Body, IdPath, Out, Page, UtcDatetime
from backend.core.errors import ApiError, Forbidden, NotFound
from backend.core.permissions import Permission
from backend.store.audit import audit
from backend.tables import ApiToken, User

router = APIRouter(prefix="/tokens", tags=["tokens"])

ScopeName = Annotated[str, Field(pattern="^(" + "|".join(SCOPES) + ")$")]


class TokenCreate(Body):
    """A new token: a name for you, its scopes, and days until it expires."""

    name: str = Field("", max_length=128)
    scopes: list[ScopeName] = Field(default_factory=lambda: ["read"], min_length=1, max_length=8)
    days: int = Field(90, ge=1, le=365)


class TokenOut(Out):
    """A token as listed (the secret is never shown again)."""

    id: int
    name: str
    prefix: str
    scopes: list[str]
    created_at: UtcDatetime
    expires_at: UtcDatetime | None
    revoked_at: UtcDatetime | None
    last_used_at: UtcDatetime | None


class TokenCreated(Out):
    """The new token and its secret: send it as ``Authorization: Bearer <token>``."""

    token: TokenOut
    secret: str


@router.get("", response_model=Page[TokenOut])
def list_tokens(
    session: SessionDep,
    page: Pagination,
    who: Annotated[Principal, Depends(require(Permission.me))],
) -> Page[TokenOut]:
    """List your API tokens."""
    query = select(ApiToken).where(ApiToken.user_id == who.user_id)
    return Page(**paginate(session, query.order_by(ApiToken.id), page, TokenOut.model_validate))


@router.post("", response_model=TokenCreated, status_code=status.HTTP_201_CREATED)
def add_token(
    body: TokenCreate,
    session: SessionDep,
    who: Annotated[Principal, Depends(require(Permission.account))],
) -> TokenCreated:
    """Create an API token for yourself; its secret is in this response only."""
    assert who.user is not None
    if who.via == "token":
        raise Forbidden(
            "Create tokens from a signed-in browser session or with `request3d tokens create`, "
            "not with another token."
        )
    try:
        check_grantable(who.user.role, body.scopes)
    except ScopeNotAllowed as exc:
        raise Forbidden(
            f"Your role ({exc.role.value}) {exc}.", details={"allowed_scopes": exc.allowed}
        ) from exc
    user = session.get(User, who.user_id)
    try:
        row, secret = create_token(
            session, user=user, scopes=body.scopes, name=body.name, days=body.days
        )
    except AccountError as exc:
        raise ApiError(str(exc), status=422, code="bad_scope") from exc
    session.commit()
    return TokenCreated(token=TokenOut.model_validate(row), secret=secret)


@router.delete("/{token_id}", response_model=TokenOut)
def revoke_token(
    token_id: IdPath,
    request: Request,
    session: SessionDep,
    who: Annotated[Principal, Depends(require(Permission.account))],
) -> TokenOut:
    """Revoke one of your tokens (admins: anyone's); it stops working at once."""
    row = session.get(ApiToken, token_id)
    if row is None or (row.user_id != who.user_id and not who.can(Permission.users_manage)):
        raise NotFound(f"No token {token_id} of yours.")
    if row.revoked_at is None:
        row.revoked_at = datetime.now(UTC)
        audit(
            session,
            actor_id=who.user_id,
            action="token.revoke",
            target=f"token:{row.id}",
            details={"prefix": row.prefix, "owner_id": row.user_id},
        )
        session.commit()
        credentials_changed(request)
    return TokenOut.model_validate(row)
