"""Recently checked credentials, so a busy client is not looked up on every request.

A bearer token or session cookie that was checked against the database less than
``auth_cache_seconds`` ago (1 s by default) is trusted again without a query, and without
the thread hop the query needs. What that costs: a token revoked, a session ended or a user
deactivated *by another process* (a second server, the CLI) still works for at most that
long. This process's own changes take effect at once: every route that revokes or changes
credentials calls :meth:`PrincipalCache.clear` after its commit (a check that was already
reading the database when that commit landed can still be trusted for up to the TTL). A
credential's own expiry is always honoured: an entry never outlives the token or session it
came from. ``0`` turns the cache off.

Each entry lasts a random 75-100% of the TTL (``spread``). Entries stored at the same
moment (a client's connections warming up together, every contractor's first request after
a restart) would otherwise expire together and be checked again together, every TTL, for
as long as the load lasts: on PostgreSQL each check is a few milliseconds of round trips in
a worker thread, and 16 at once stalled the event loop for 40-130 ms once a second (the
sketch benchmark's p99 at 300/s, docs/benchmarks.md, API).

Keys are the credentials' SHA-256 hashes (the same ones the database stores), never the
credentials themselves.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Generic, TypeVar

from backend.tables import as_utc

T = TypeVar("T")
MAX_ENTRIES = 10_000
SPREAD = 0.25
"""Entries expire at a random moment in the last quarter of the TTL (see the module)."""


@dataclass(frozen=True)
class _Entry(Generic[T]):
    value: T
    until: float
    """``time.monotonic()`` after which the entry is stale."""
    expires_at: datetime | None
    """The credential's own expiry (aware UTC), if it has one."""


class PrincipalCache(Generic[T]):
    """A small TTL map from a credential hash to who it authenticated."""

    def __init__(
        self,
        ttl_s: float,
        *,
        max_entries: int = MAX_ENTRIES,
        clock: Callable[[], float] = time.monotonic,
        spread: float = SPREAD,
        rng: random.Random | None = None,
    ) -> None:
        if not 0.0 <= spread < 1.0:
            raise ValueError(f"spread must be in [0, 1), got {spread}")
        self.ttl_s = ttl_s
        self._clock = clock
        self._spread = spread
        self._rng = rng or random.Random()
        self._max_entries = max_entries
        self._entries: dict[str, _Entry[T]] = {}
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        """False when the TTL is 0 (every request is checked against the database)."""
        return self.ttl_s > 0

    def get(self, key: str) -> T | None:
        """The value stored for ``key`` if it is still fresh and its credential unexpired."""
        entry = self._entries.get(key)
        if entry is None:
            return None
        if self._clock() >= entry.until or (
            entry.expires_at is not None and datetime.now(UTC) >= entry.expires_at
        ):
            with self._lock:
                if self._entries.get(key) is entry:
                    del self._entries[key]
            return None
        return entry.value

    def put(self, key: str, value: T, *, expires_at: datetime | None = None) -> None:
        """Remember ``value`` for ``key`` for a random ``1 - spread`` to 1 times the TTL
        (less if ``expires_at`` comes first; a naive one is taken to be UTC)."""
        if not self.enabled:
            return
        expires_at = as_utc(expires_at)
        now = self._clock()
        with self._lock:
            if len(self._entries) >= self._max_entries:
                self._entries = {k: e for k, e in self._entries.items() if e.until > now}
                if len(self._entries) >= self._max_entries:
                    self._entries.clear()
            lifetime = self.ttl_s * (1.0 - self._spread * self._rng.random())
            self._entries[key] = _Entry(value, now + lifetime, expires_at)

    def clear(self) -> None:
        """Forget everything (after this process revoked or changed a credential)."""
        with self._lock:
            self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)
