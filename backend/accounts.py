"""Users, passwords and API tokens (no web framework here: used by the API and the CLI)."""

from __future__ import annotations

import re
import secrets
from datetime import UTC, datetime, timedelta

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.core.security import secret_hash
from backend.tables import ApiToken, AuditEntry, Role, User

USERNAME_PATTERN = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
"""Usernames; check with ``fullmatch`` (``match`` lets ``$`` accept a trailing newline)."""
MIN_PASSWORD_LENGTH = 10
TOKEN_PREFIX = "r3d"
DEFAULT_TOKEN_DAYS = 90

# Scopes an API token can carry. A token never grants more than its owner's role allows.
SCOPES: dict[str, str] = {
    "read": "read everything the owner's role may read",
    "write": "state-changing requests the owner's role may make (datasets, sketches, ...)",
    "jobs": "launch, cancel and retry jobs",
    "teleop:lockstep": "drive the arena in lockstep mode (service tokens for scripted clients)",
}

_hasher = PasswordHasher()


class AccountError(ValueError):
    """A request about accounts that cannot be done as asked; the message says why."""


class ScopeNotAllowed(AccountError):
    """A token would carry scopes its owner's role may not grant (``allowed``: those it may)."""

    def __init__(self, role: Role, extra: list[str], allowed: list[str]) -> None:
        super().__init__(f"may not grant scope(s) {extra}; it may grant {allowed}")
        self.role, self.extra, self.allowed = role, extra, allowed


def check_grantable(role: Role, scopes: list[str]) -> None:
    """Raise :class:`ScopeNotAllowed` for known scopes ``role`` may not grant (the rule of
    ``POST /api/v1/tokens`` and ``request3d tokens create``; unknown scopes are
    :func:`create_token`'s to refuse)."""
    from backend.core.permissions import scopes_for_role

    allowed = scopes_for_role(role)
    extra = sorted((set(scopes) & set(SCOPES)) - set(allowed))
    if extra:
        raise ScopeNotAllowed(role, extra, allowed)


def generate_password() -> str:
    """A random password good for a one-time print."""
    return secrets.token_urlsafe(18)


def hash_password(password: str) -> str:
    """Argon2id hash of a password."""
    return _hasher.hash(password)


def verify_password(password_hash: str | None, password: str) -> bool:
    """True if the password matches the stored hash (constant-time inside argon2)."""
    if not password_hash:
        return False
    try:
        return _hasher.verify(password_hash, password)
    except (VerificationError, InvalidHashError):
        return False


def create_user(
    session: Session, *, username: str, role: Role, password: str, actor_id: int | None = None
) -> User:
    """Create a user with a hashed password and write it to the audit log."""
    if not USERNAME_PATTERN.fullmatch(username):
        raise AccountError(
            f"invalid username {username!r}: use 1-64 letters, digits, '.', '_' or '-'"
        )
    if len(password) < MIN_PASSWORD_LENGTH:
        raise AccountError(f"password too short: at least {MIN_PASSWORD_LENGTH} characters")
    # Case-insensitively: "rita" and "Rita" would be two accounts one person cannot tell apart.
    taken = session.scalar(
        select(User.username).where(func.lower(User.username) == username.lower())
    )
    if taken is not None:
        raise AccountError(
            f"user {username!r} already exists"
            if taken == username
            else f"user {taken!r} already exists (usernames differ by more than case)"
        )
    user = User(username=username, role=role, password_hash=hash_password(password))
    session.add(user)
    session.flush()
    session.add(
        AuditEntry(
            user_id=actor_id,
            action="user.create",
            target=f"user:{user.id}",
            details={"username": username, "role": role.value},
        )
    )
    return user


def create_token(
    session: Session,
    *,
    user: User,
    scopes: list[str],
    name: str = "",
    days: int | None = DEFAULT_TOKEN_DAYS,
    actor_id: int | None = None,
) -> tuple[ApiToken, str]:
    """Create an API token; returns the row and the plain token (shown once, never stored)."""
    unknown = sorted(set(scopes) - set(SCOPES))
    if unknown:
        raise AccountError(f"unknown scope(s) {unknown}; valid scopes: {sorted(SCOPES)}")
    prefix = secrets.token_hex(4)
    plain = f"{TOKEN_PREFIX}_{prefix}_{secrets.token_urlsafe(32)}"
    expires_at = datetime.now(UTC) + timedelta(days=days) if days else None
    row = ApiToken(
        user_id=user.id,
        name=name,
        prefix=prefix,
        token_hash=secret_hash(plain),  # 256 random bits: a fast hash is safe
        scopes=sorted(set(scopes)),
        expires_at=expires_at,
    )
    session.add(row)
    session.flush()
    session.add(
        AuditEntry(
            user_id=actor_id if actor_id is not None else user.id,
            action="token.create",
            target=f"token:{row.id}",
            details={"owner": user.username, "scopes": row.scopes, "prefix": prefix},
        )
    )
    return row, plain


def token_live(token: ApiToken, *, now: datetime | None = None) -> bool:
    """True if the token is neither revoked nor expired (the API checks every bearer token
    with this)."""
    if token.revoked_at is not None:
        return False
    return token.expires_at is None or token.expires_at > (now or datetime.now(UTC))
