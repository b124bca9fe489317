"""Browser sessions, CSRF tokens, one-time login links and the login rate limiter.

- The session cookie holds a random token; ``browser_sessions`` stores its SHA-256, so
  logout (and deactivating a user) ends a session at once on every server.
- The CSRF token is an HMAC of the session token under the secret key: nothing to store,
  tied to one session, useless after logout. Every state-changing request authenticated by
  the cookie must send it in ``X-CSRF-Token`` (bearer-token requests need none: browsers do
  not attach them by themselves).
- Failed logins are counted per (username, client address), per address and per username in
  a sliding window; over a limit, login answers 429 with ``Retry-After`` before checking the
  password (:class:`LoginRateLimiter` says which limit applies when). The counts
  are rows in the database (``login_attempts``), so a restart forgets nothing and every
  server of a scaled deployment counts the same attempts (:class:`LoginRateLimiter`).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session, sessionmaker

from backend.tables import AuditEntry, BrowserSession, LoginAttempt, LoginLink, User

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
    if row.expires_at <= datetime.now(UTC):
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


@dataclass(frozen=True)
class LoginAttemptRecord:
    """An attempt the limiter let through: forget it with :meth:`LoginRateLimiter.succeeded`."""

    pair_key: str
    row_ids: tuple[int, ...]


class LoginRateLimiter:
    """Sign-in attempts counted in a sliding window, so that brute force stays slow and a
    stranger cannot lock anyone out (issue 26: five wrong guesses used to lock the real user
    out for the window, from anywhere).

    Three counts, each with its limit:

    - per (username, client address), ``per_user`` (5): one address guessing one account;
    - per client address, ``per_ip`` (20): one address guessing many accounts;
    - per username, ``per_account`` (100): many addresses guessing one account. Over it,
      an address with no attempts in the window still gets through (the real user, at
      home), so a distributed guesser gets one guess per fresh address and the owner is
      not locked out.

    The attempts are rows of ``login_attempts``, so every server process of a deployment
    (and a restarted one) counts the same attempts. :meth:`attempt` counts an attempt
    before the password is checked, in one write transaction with the check of the limits,
    so that concurrent guesses count against each other; a success forgets the (username,
    address) attempts and this attempt's own rows, so only failures stay counted. On SQLite
    write transactions run one at a time and the limits are exact; on PostgreSQL concurrent
    attempts can each pass the check before they see each other, at most one per
    concurrent request over a limit.
    """

    def __init__(
        self,
        sessions: sessionmaker[Session],
        *,
        per_user: int,
        per_ip: int,
        per_account: int | None = None,
        window_s: float,
        clock: Callable[[], datetime] = lambda: datetime.now(UTC),
    ) -> None:
        self.sessions = sessions
        self.per_user = per_user
        self.per_ip = per_ip
        self.per_account = per_account if per_account is not None else 20 * per_user
        self.window = timedelta(seconds=window_s)
        self.clock = clock

    def attempt(self, username: str, ip: str) -> LoginAttemptRecord:
        """Count one attempt, or raise :class:`LoginThrottled` (counting nothing) when the
        (username, address) pair, the address or the username used up its attempts within
        the window (the username's only for addresses with attempts of their own)."""
        now = self.clock()
        since = now - self.window
        name = username.lower()
        pair = (f"ua:{name}|{ip}"[:200], self.per_user)
        address = (f"ip:{ip}"[:200], self.per_ip)
        account = (f"u:{name}"[:200], self.per_account)
        with self.sessions() as session, session.begin():
            session.execute(delete(LoginAttempt).where(LoginAttempt.at <= since))
            waits = []
            fresh_address = False
            for key, limit in (pair, address, account):
                times = session.scalars(
                    select(LoginAttempt.at)
                    .where(LoginAttempt.key == key, LoginAttempt.at > since)
                    .order_by(LoginAttempt.at)
                ).all()
                if key == address[0]:
                    fresh_address = not times
                if len(times) >= limit and not (key == account[0] and fresh_address):
                    oldest_that_counts = times[len(times) - limit]
                    waits.append((oldest_that_counts + self.window - now).total_seconds())
            if waits:
                raise LoginThrottled(max(max(waits), 0.0))
            rows = [LoginAttempt(key=key, at=now) for key, _ in (pair, address, account)]
            session.add_all(rows)
            session.flush()
            return LoginAttemptRecord(pair[0], tuple(row.id for row in rows))

    def succeeded(self, record: LoginAttemptRecord) -> None:
        """Forget the (username, address) attempts and this attempt's own rows."""
        with self.sessions() as session, session.begin():
            session.execute(
                delete(LoginAttempt).where(
                    (LoginAttempt.key == record.pair_key) | LoginAttempt.id.in_(record.row_ids)
                )
            )


class LoginThrottled(Exception):
    """Too many sign-in attempts: ``retry_after`` seconds until the next may go ahead."""

    def __init__(self, retry_after: float) -> None:
        super().__init__(f"too many sign-in attempts; retry after {retry_after:.0f} s")
        self.retry_after = retry_after
