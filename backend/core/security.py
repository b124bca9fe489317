"""Browser sessions, CSRF tokens, one-time login links and the login rate limiter.

- The session cookie holds a random token; ``browser_sessions`` stores its SHA-256, so
  logout (and deactivating a user) ends a session at once on every server.
- The CSRF token is an HMAC of the session token under the secret key: nothing to store,
  tied to one session, useless after logout. Every state-changing request authenticated by
  the cookie must send it in ``X-CSRF-Token`` (bearer-token requests need none: browsers do
  not attach them by themselves).
- Failed logins are counted per username and per client address in a sliding window; over
  the limit, login answers 429 with ``Retry-After`` before checking the password. The counts
  live in the server process (a restart forgets them; each server of a scaled deployment
  counts its own), which bounds guessing without a write per attempt.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import secrets
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable
from datetime import UTC, datetime, timedelta

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from backend.tables import AuditEntry, BrowserSession, LoginLink, User

SESSION_COOKIE = "request3d_session"
CSRF_HEADER = "X-CSRF-Token"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def new_secret() -> str:
    """256 bits of randomness, URL-safe."""
    return secrets.token_urlsafe(32)


def secret_hash(plain: str) -> str:
    """SHA-256 hex of a random secret (fine for high-entropy tokens; never for passwords)."""
    return hashlib.sha256(plain.encode()).hexdigest()


def csrf_token_for(signing_key: str, session_token: str) -> str:
    """The CSRF token that belongs to a session token."""
    mac = hmac.new(signing_key.encode(), b"csrf:" + session_token.encode(), hashlib.sha256)
    return base64.urlsafe_b64encode(mac.digest()).decode().rstrip("=")


def csrf_valid(signing_key: str, session_token: str, presented: str | None) -> bool:
    """True if ``presented`` is the session's CSRF token (constant-time)."""
    if not presented:
        return False
    return hmac.compare_digest(csrf_token_for(signing_key, session_token), presented)


def _aware(value: datetime | None) -> datetime | None:
    # SQLite hands back naive datetimes; everything is stored as UTC.
    if value is not None and value.tzinfo is None:
        return value.replace(tzinfo=UTC)
    return value


def create_session(
    session: Session, *, user: User, hours: float, ip: str | None = None
) -> tuple[BrowserSession, str]:
    """A new browser session row; returns it and the plain cookie token."""
    plain = new_secret()
    row = BrowserSession(
        user_id=user.id,
        token_hash=secret_hash(plain),
        expires_at=datetime.now(UTC) + timedelta(hours=hours),
        ip=ip,
    )
    session.add(row)
    session.flush()
    return row, plain


def find_session(session: Session, plain: str) -> tuple[BrowserSession, User] | None:
    """The live session and its active user for a cookie token, or None."""
    found = session.execute(
        select(BrowserSession, User)
        .join(User, User.id == BrowserSession.user_id)
        .where(BrowserSession.token_hash == secret_hash(plain))
    ).first()
    if found is None:
        return None
    row, user = found
    if row.revoked_at is not None or not user.is_active:
        return None
    if _aware(row.expires_at) <= datetime.now(UTC):
        return None
    return row, user


def revoke_session(session: Session, plain: str) -> int | None:
    """End the session with this cookie token; returns its user id (None if none was live)."""
    row = session.scalar(
        select(BrowserSession).where(
            BrowserSession.token_hash == secret_hash(plain), BrowserSession.revoked_at.is_(None)
        )
    )
    if row is None:
        return None
    row.revoked_at = datetime.now(UTC)
    return row.user_id


def create_login_link(
    session: Session, *, user: User, hours: float, actor_id: int | None = None
) -> str:
    """A one-time login token for a user (put it in ``/login?once=<token>``)."""
    plain = new_secret()
    row = LoginLink(
        user_id=user.id,
        token_hash=secret_hash(plain),
        expires_at=datetime.now(UTC) + timedelta(hours=hours),
    )
    session.add(row)
    session.flush()
    session.add(
        AuditEntry(
            user_id=actor_id,
            action="login_link.create",
            target=f"user:{user.id}",
            details={"username": user.username, "link_id": row.id},
        )
    )
    return plain


def consume_login_link(session: Session, plain: str) -> User | None:
    """Use a one-time login token: returns its active user once, None ever after."""
    now = datetime.now(UTC)
    # One conditional UPDATE: of two racing uses, exactly one sees a row change.
    link_id = session.scalar(
        update(LoginLink)
        .where(
            LoginLink.token_hash == secret_hash(plain),
            LoginLink.used_at.is_(None),
            LoginLink.expires_at > now,
        )
        .values(used_at=now)
        .returning(LoginLink.id)
    )
    if link_id is None:
        return None
    link = session.get(LoginLink, link_id)
    user = session.get(User, link.user_id) if link else None
    if user is None or not user.is_active:
        return None
    return user


class LoginRateLimiter:
    """Failed logins per username and per client address in a sliding window."""

    def __init__(
        self,
        *,
        per_user: int,
        per_ip: int,
        window_s: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.per_user = per_user
        self.per_ip = per_ip
        self.window_s = window_s
        self.clock = clock
        self._lock = threading.Lock()
        self._failures: dict[str, deque[float]] = defaultdict(deque)

    def _prune(self, key: str, now: float) -> deque[float]:
        q = self._failures[key]
        while q and q[0] <= now - self.window_s:
            q.popleft()
        if not q:
            self._failures.pop(key, None)
        return q

    def retry_after(self, username: str, ip: str) -> float | None:
        """Seconds until another attempt is allowed, or None if it is allowed now."""
        now = self.clock()
        waits = []
        with self._lock:
            for key, limit in ((f"u:{username.lower()}", self.per_user), (f"ip:{ip}", self.per_ip)):
                q = self._prune(key, now)
                if len(q) >= limit:
                    waits.append(q[len(q) - limit] + self.window_s - now)
        return max(waits) if waits else None

    def record_failure(self, username: str, ip: str) -> None:
        """Count one failed attempt against the username and the address."""
        now = self.clock()
        with self._lock:
            self._failures[f"u:{username.lower()}"].append(now)
            self._failures[f"ip:{ip}"].append(now)

    def record_success(self, username: str) -> None:
        """Forget the username's failures (the address keeps its count)."""
        with self._lock:
            self._failures.pop(f"u:{username.lower()}", None)
