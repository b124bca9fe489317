"""User management (admins)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, status
from pydantic import Field
from sqlalchemy import func, select, update

from backend.accounts import (
    MIN_PASSWORD_LENGTH,
    USERNAME_PATTERN,
    AccountError,
    create_user,
    generate_password,
    hash_password,
)
from backend.api.deps import (
    Pagination,
    Principal,
    SessionDep,
    SettingsDep,
    credentials_changed,
    get_or_404,
    paginate,
    require,
)
from backend.api.schemas import Body, IdPath, Out, Page, UserOut
from backend.core.errors import Conflict
from backend.core.permissions import Permission
from backend.core.security import create_login_link
from backend.store.audit import audit
from backend.tables import BrowserSession, Role, User

router = APIRouter(prefix="/users", tags=["users"])
Admin = Annotated[Principal, Depends(require(Permission.users_manage))]


class UserCreate(Body):
    """A new account; without a password one is generated and returned once."""

    username: str = Field(min_length=1, max_length=64, pattern=USERNAME_PATTERN.pattern)
    role: Role
    password: str | None = Field(None, min_length=MIN_PASSWORD_LENGTH, max_length=1024)


class UserCreated(Out):
    """The new user, and its generated password (shown this once), if one was generated."""

    user: UserOut
    password: str | None


class UserUpdate(Body):
    """Fields to change; leave out what stays."""

    role: Role | None = None
    is_active: bool | None = None
    password: str | None = Field(None, min_length=MIN_PASSWORD_LENGTH, max_length=1024)


class LoginLinkOut(Out):
    """A one-time sign-in link for the user (works once, expires)."""

    url: str
    expires_in_hours: float


@router.get("", response_model=Page[UserOut])
def list_users(
    session: SessionDep,
    page: Pagination,
    _: Admin,
    role: Annotated[Role | None, Query(description="Only this role.")] = None,
) -> Page[UserOut]:
    """List user accounts."""
    query = select(User)
    if role is not None:
        query = query.where(User.role == role)
    return Page(**paginate(session, query.order_by(User.id), page, UserOut.model_validate))


@router.post("", response_model=UserCreated, status_code=status.HTTP_201_CREATED)
def add_user(body: UserCreate, session: SessionDep, who: Admin) -> UserCreated:
    """Create a user account."""
    password = body.password or generate_password()
    try:
        user = create_user(
            session, username=body.username, role=body.role, password=password, actor_id=who.user_id
        )
    except AccountError as exc:
        raise Conflict(str(exc)) from exc
    session.commit()
    return UserCreated(
        user=UserOut.model_validate(user), password=None if body.password else password
    )


def _get_user(session: SessionDep, user_id: IdPath) -> User:
    user = get_or_404(session, User, user_id, "user")
    return user


@router.get("/{user_id}", response_model=UserOut)
def read_user(user_id: IdPath, session: SessionDep, _: Admin) -> UserOut:
    """One user account."""
    return UserOut.model_validate(_get_user(session, user_id))


@router.patch("/{user_id}", response_model=UserOut)
def change_user(
    user_id: IdPath, body: UserUpdate, request: Request, session: SessionDep, who: Admin
) -> UserOut:
    """Change a user's role, active flag or password (deactivating ends their sessions)."""
    user = _get_user(session, user_id)
    changes: dict[str, object] = {}
    losing_admin = user.role == Role.admin and (
        (body.role is not None and body.role != Role.admin) or body.is_active is False
    )
    if losing_admin:
        admins = session.scalar(
            select(func.count()).where(User.role == Role.admin, User.is_active.is_(True))
        )
        if (admins or 0) <= 1:
            raise Conflict("This is the last active admin; make another admin first.")
    if body.role is not None and body.role != user.role:
        changes["role"] = [user.role.value, body.role.value]
        user.role = body.role
    if body.is_active is not None and body.is_active != user.is_active:
        changes["is_active"] = [user.is_active, body.is_active]
        user.is_active = body.is_active
    if body.password is not None:
        user.password_hash = hash_password(body.password)
        changes["password"] = "reset"
    if not changes:
        return UserOut.model_validate(user)  # nothing to change: nothing written
    if body.is_active is False or body.password is not None:
        session.execute(
            update(BrowserSession)
            .where(BrowserSession.user_id == user.id, BrowserSession.revoked_at.is_(None))
            .values(revoked_at=datetime.now(UTC))
        )
    audit(
        session,
        actor_id=who.user_id,
        action="user.update",
        target=f"user:{user.id}",
        details=changes,
    )
    session.commit()
    credentials_changed(request)
    return UserOut.model_validate(user)


@router.post("/{user_id}/login-link", response_model=LoginLinkOut, status_code=201)
def make_login_link(
    user_id: IdPath, session: SessionDep, settings: SettingsDep, who: Admin
) -> LoginLinkOut:
    """A one-time sign-in link for a user (e.g. to hand a new contractor their account)."""
    user = _get_user(session, user_id)
    if not user.is_active:
        raise Conflict(f"User {user.username!r} is deactivated.")
    token = create_login_link(
        session, user=user, hours=settings.login_link_hours, actor_id=who.user_id
    )
    session.commit()
    return LoginLinkOut(
        url=f"{settings.resolved_public_url}/login?once={token}",
        expires_in_hours=settings.login_link_hours,
    )
