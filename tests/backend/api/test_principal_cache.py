"""The cache of recently checked credentials (``auth_cache_seconds``)."""

from __future__ import annotations

import random
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event, update
from support.api import assert_error, build_api

from backend.api.principal_cache import PrincipalCache
from backend.tables import ApiToken


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_entries_last_the_ttl_and_never_outlive_their_credential() -> None:
    clock = Clock()
    cache: PrincipalCache[str] = PrincipalCache(2.0, clock=clock, spread=0.0)
    cache.put("a", "ann")
    cache.put("b", "bob", expires_at=datetime.now(UTC) - timedelta(seconds=1))
    cache.put("c", "cat", expires_at=(datetime.now(UTC) + timedelta(hours=1)).replace(tzinfo=None))
    assert cache.get("a") == "ann" and cache.get("c") == "cat"
    assert cache.get("b") is None  # the token itself has expired
    clock.now += 1.9
    assert cache.get("a") == "ann"
    clock.now += 0.2
    assert cache.get("a") is None and cache.get("c") is None
    assert len(cache) == 0  # stale entries are dropped when met


def test_entries_stored_together_expire_spread_over_the_last_quarter_of_the_ttl() -> None:
    # So that credentials first seen together are not all checked again together, every
    # TTL, for as long as the load lasts.
    clock = Clock()
    cache: PrincipalCache[int] = PrincipalCache(1.0, clock=clock, rng=random.Random(0))
    for i in range(400):
        cache.put(f"k{i}", i)
    alive = []
    for k in range(11):  # 0.70, 0.73, ... 1.00 s after the put
        clock.now = 100.0 + 0.70 + 0.03 * k
        alive.append(sum(cache.get(f"k{i}") is not None for i in range(400)))
    assert alive[:2] == [400, 400]  # nothing before 0.75 TTL
    assert alive[-1] == 0  # nothing after the TTL
    drops = [a - b for a, b in zip(alive, alive[1:], strict=False)]
    # 48 expected in every 0.03 s from 0.76 on (400 entries over 0.25 s)
    assert all(25 <= d <= 75 for d in drops[2:]), (alive, drops)
    with pytest.raises(ValueError, match="spread"):
        PrincipalCache(1.0, spread=1.0)


def test_clear_forgets_everything_and_a_zero_ttl_stores_nothing() -> None:
    cache: PrincipalCache[str] = PrincipalCache(60.0)
    cache.put("a", "ann")
    cache.clear()
    assert cache.get("a") is None
    off: PrincipalCache[str] = PrincipalCache(0.0)
    off.put("a", "ann")
    assert not off.enabled and off.get("a") is None and len(off) == 0


def test_the_cache_is_bounded() -> None:
    clock = Clock()
    cache: PrincipalCache[int] = PrincipalCache(1.0, max_entries=3, clock=clock)
    for i in range(3):
        cache.put(f"k{i}", i)
    clock.now += 2  # all three stale: making room drops them
    cache.put("new", 9)
    assert len(cache) == 1 and cache.get("new") == 9
    for i in range(5):
        cache.put(f"fresh{i}", i)
    assert len(cache) <= 3


def _token_queries(app, client: TestClient) -> int:  # noqa: ANN001
    """Queries of api_tokens while ``client`` asks who it is."""
    seen: list[str] = []

    def record(conn, cursor, statement, *args) -> None:  # noqa: ANN001
        seen.append(statement)

    event.listen(app.state.engine, "before_cursor_execute", record)
    try:
        assert client.get("/api/v1/me").status_code == 200
    finally:
        event.remove(app.state.engine, "before_cursor_execute", record)
    return sum(s.lstrip().upper().startswith("SELECT") and "api_tokens" in s for s in seen)


def test_a_recently_checked_token_is_not_looked_up_again(tmp_path: Path, database_url: str) -> None:
    for ttl, lookups in ((1.0, 0), (0.0, 1)):
        api = build_api(
            tmp_path / str(ttl),
            database_url,
            auth_cache_seconds=ttl,
            artifacts_dir=tmp_path / "artifacts",  # one database, one artifact store
        )
        api.user(f"rita{ttl:.0f}", "researcher")
        client = api.bearer(f"rita{ttl:.0f}", ["read"])
        assert _token_queries(api.app, client) == 1  # first sight: checked in the database
        assert _token_queries(api.app, client) == lookups
        api.app.state.engine.dispose()


def test_revocations_apply_at_once_here_and_within_the_ttl_elsewhere(
    tmp_path: Path, database_url: str
) -> None:
    api = build_api(tmp_path, database_url, auth_cache_seconds=300)
    api.user("rita", "researcher")
    plain = api.token("rita", ["read"])
    bearer = TestClient(api.app, headers={"Authorization": f"Bearer {plain}"})
    assert bearer.get("/api/v1/me").status_code == 200
    # Revoked by another process (straight in the database): this server trusts its recent
    # check for up to auth_cache_seconds. That is the documented trade-off.
    with api.db() as session:
        session.execute(update(ApiToken).values(revoked_at=datetime.now(UTC)))
    assert bearer.get("/api/v1/me").status_code == 200
    # Any credential change through this server makes it check everything again.
    admin = api.login("ada", "admin")
    made = admin.post("/api/v1/tokens", json={"scopes": ["read"]}).json()
    assert admin.delete(f"/api/v1/tokens/{made['token']['id']}").status_code == 200
    assert_error(bearer.get("/api/v1/me"), 401, "unauthorized")
    api.app.state.engine.dispose()


def test_a_deactivated_users_cached_credentials_stop_at_once(
    tmp_path: Path, database_url: str
) -> None:
    api = build_api(tmp_path, database_url, auth_cache_seconds=300)
    admin = api.login("ada", "admin")
    ann = api.login("ann", "contractor")
    api.token("ann", ["read"])
    ann_bearer = api.bearer("ann", ["read"])
    assert ann.get("/api/v1/me").status_code == 200
    assert ann_bearer.get("/api/v1/me").status_code == 200
    ann_id = ann.get("/api/v1/me").json()["user"]["id"]
    assert admin.patch(f"/api/v1/users/{ann_id}", json={"is_active": False}).status_code == 200
    assert_error(ann.get("/api/v1/me"), 401)
    assert_error(ann_bearer.get("/api/v1/me"), 401)
    api.app.state.engine.dispose()
