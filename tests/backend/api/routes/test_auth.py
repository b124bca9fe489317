"""Sign-in, sessions, CSRF, rate limiting, API tokens, one-time login links."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update
from support.api import PASSWORD, Api, assert_error, build_api

from backend.bootstrap import first_run
from backend.tables import ApiToken, AuditEntry, BrowserSession, Role, User


def test_login_sets_a_strict_cookie_and_returns_the_csrf_token(api: Api) -> None:
    api.user("ann", "contractor")
    client = api.client()
    response = client.post("/api/v1/auth/login", json={"username": "ann", "password": PASSWORD})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["user"]["username"] == "ann" and body["user"]["role"] == "contractor"
    assert len(body["csrf_token"]) >= 32
    cookie = response.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=lax" in cookie and "secure" not in cookie
    me = client.get("/api/v1/me").json()
    assert me["user"]["username"] == "ann" and me["via"] == "session"
    assert me["csrf_token"] == body["csrf_token"]
    assert "sketch" in me["permissions"] and "datasets:write" not in me["permissions"]


def test_cookie_is_secure_behind_https(tmp_path: Path, sqlite_url: str) -> None:
    api = build_api(tmp_path, sqlite_url, public_url="https://request3d.example.org")
    api.user("ann", "contractor")
    response = api.client().post(
        "/api/v1/auth/login", json={"username": "ann", "password": PASSWORD}
    )
    assert "secure" in response.headers["set-cookie"].lower()


def test_state_changing_cookie_requests_need_the_csrf_token(api: Api) -> None:
    client = api.login("olga", "operator")
    token = client.headers.pop("X-CSRF-Token")
    body = {"objective": "random", "n_clips": 3}
    assert_error(client.post("/api/v1/rounds", json=body), 403, "csrf_failed")
    wrong = client.post("/api/v1/rounds", json=body, headers={"X-CSRF-Token": "x" * 43})
    assert_error(wrong, 403, "csrf_failed")
    with api.db() as session:
        assert session.scalar(select(AuditEntry).where(AuditEntry.action == "round.create")) is None
    ok = client.post("/api/v1/rounds", json=body, headers={"X-CSRF-Token": token})
    assert ok.status_code == 201, ok.text
    # Reads need no token.
    assert client.get("/api/v1/rounds").status_code == 200


def test_logout_ends_the_session_everywhere(api: Api) -> None:
    client = api.login("ann", "contractor")
    cookie = client.cookies.get("request3d_session")
    assert client.post("/api/v1/auth/logout").status_code == 200
    other = api.client()
    other.cookies.set("request3d_session", cookie)
    assert_error(other.get("/api/v1/me"), 401, "unauthorized")


def test_wrong_password_and_unknown_user_look_the_same(api: Api) -> None:
    api.user("ann", "contractor")
    client = api.client()
    wrong = client.post("/api/v1/auth/login", json={"username": "ann", "password": "nope" * 3})
    unknown = client.post("/api/v1/auth/login", json={"username": "zed", "password": "nope" * 3})
    assert (
        assert_error(wrong, 401, "bad_credentials")["message"]
        == (assert_error(unknown, 401, "bad_credentials")["message"])
    )


def test_deactivated_users_cannot_sign_in_or_use_sessions(api: Api) -> None:
    admin = api.login("root", "admin")
    client = api.login("ann", "contractor")
    with api.db() as session:
        ann_id = session.scalar(select(User.id).where(User.username == "ann"))
    assert admin.patch(f"/api/v1/users/{ann_id}", json={"is_active": False}).status_code == 200
    assert_error(client.get("/api/v1/me"), 401)
    again = api.client().post("/api/v1/auth/login", json={"username": "ann", "password": PASSWORD})
    assert_error(again, 401, "bad_credentials")


def test_login_is_rate_limited_per_username_and_address(sqlite_api: Api) -> None:
    api = sqlite_api
    api.user("ann", "contractor")
    client = api.client()
    limit = api.settings.login_failures_per_user
    for _ in range(limit):
        bad = client.post("/api/v1/auth/login", json={"username": "ann", "password": "x" * 12})
        assert bad.status_code == 401
    # Over the limit even the right password is refused, before it is checked.
    blocked = client.post("/api/v1/auth/login", json={"username": "ann", "password": PASSWORD})
    error = assert_error(blocked, 429, "too_many_requests")
    assert int(blocked.headers["retry-after"]) >= 1
    assert error["details"]["retry_after_s"] == int(blocked.headers["retry-after"])
    # Another username from the same address is not blocked yet, nor ann elsewhere.
    api.user("bob", "contractor")
    ok = client.post("/api/v1/auth/login", json={"username": "bob", "password": PASSWORD})
    assert ok.status_code == 200
    elsewhere = TestClient(api.app, client=("192.0.2.44", 50000))
    ok = elsewhere.post("/api/v1/auth/login", json={"username": "ann", "password": PASSWORD})
    assert ok.status_code == 200


def test_login_is_rate_limited_per_address(tmp_path: Path, sqlite_url: str) -> None:
    api = build_api(tmp_path, sqlite_url, login_failures_per_ip=3, login_failures_per_user=100)
    client = api.client()
    for i in range(3):
        body = {"username": f"user{i}", "password": "x" * 12}
        assert client.post("/api/v1/auth/login", json=body).status_code == 401
    blocked = client.post("/api/v1/auth/login", json={"username": "new", "password": "x" * 12})
    assert_error(blocked, 429, "too_many_requests")


def test_rate_limiter_window_slides_and_success_forgets(database_url: str) -> None:
    from backend.core.db import make_engine, make_sessionmaker
    from backend.core.security import LoginRateLimiter, LoginThrottled
    from backend.migrate import upgrade

    upgrade(database_url)
    engine = make_engine(database_url)
    now = [datetime(2026, 1, 1, tzinfo=UTC)]
    limiter = LoginRateLimiter(
        make_sessionmaker(engine), per_user=2, per_ip=3, window_s=60, clock=lambda: now[0]
    )
    try:
        limiter.attempt("ann", "1.2.3.4")
        now[0] += timedelta(seconds=30)
        limiter.attempt("Ann", "1.2.3.4")  # usernames count case-insensitively
        with pytest.raises(LoginThrottled) as throttled:
            limiter.attempt("ann", "1.2.3.4")
        assert throttled.value.retry_after == 30  # until the first attempt leaves the window
        limiter.attempt("ann", "5.6.7.8")  # another address is not locked out
        now[0] += timedelta(seconds=31)
        ok = limiter.attempt("ann", "1.2.3.4")  # the first left the window
        limiter.succeeded(ok)  # forgets ann's attempts from here and this one's rows
        limiter.attempt("ann", "1.2.3.4")
        # The address has 1 + 1 failures left in the window now, the successful attempt's
        # row forgotten; a third is its last, a fourth is refused for any username.
        limiter.attempt("cy", "1.2.3.4")
        with pytest.raises(LoginThrottled):
            limiter.attempt("bob", "1.2.3.4")
    finally:
        engine.dispose()


def test_a_stranger_cannot_lock_an_account_out(tmp_path: Path, sqlite_url: str) -> None:
    """Issue 26: five wrong sign-ins from anywhere locked the real user out."""
    api = build_api(tmp_path, sqlite_url)
    api.user("root", "admin")
    stranger = TestClient(api.app, client=("203.0.113.9", 40000))
    for _ in range(api.settings.login_failures_per_user):
        bad = stranger.post("/api/v1/auth/login", json={"username": "root", "password": "x" * 12})
        assert bad.status_code == 401
    good = {"username": "root", "password": PASSWORD}
    assert_error(stranger.post("/api/v1/auth/login", json=good), 429, "too_many_requests")
    owner = TestClient(api.app, client=("198.51.100.7", 40000))
    assert owner.post("/api/v1/auth/login", json=good).status_code == 200


def test_many_addresses_meet_the_account_ceiling_but_a_fresh_one_gets_through(
    database_url: str,
) -> None:
    from backend.core.db import make_engine, make_sessionmaker
    from backend.core.security import LoginRateLimiter, LoginThrottled
    from backend.migrate import upgrade

    upgrade(database_url)
    engine = make_engine(database_url)
    limiter = LoginRateLimiter(
        make_sessionmaker(engine), per_user=5, per_ip=20, per_account=4, window_s=60
    )
    try:
        for i in range(4):  # four addresses, one guess each: the account's ceiling
            limiter.attempt("root", f"10.0.0.{i}")
        for known in ("10.0.0.0", "10.0.0.1"):  # these failed before: the ceiling holds
            with pytest.raises(LoginThrottled):
                limiter.attempt("root", known)
        # An address with no failures gets its one try (the owner, or one guess per address
        # for a distributed guesser), and is counted like any other.
        limiter.attempt("root", "192.0.2.1")
        with pytest.raises(LoginThrottled):
            limiter.attempt("root", "192.0.2.1")
    finally:
        engine.dispose()


def test_password_changes_are_counted_like_sign_ins(api: Api) -> None:
    """Issue 26: POST /me/password was an unlimited password oracle."""
    client = api.login("ann", "contractor")
    limit = api.settings.login_failures_per_user
    wrong = {"current_password": "not my password", "new_password": "a new long password"}
    for _ in range(limit - 1):  # the sign-in that made the session was a success
        assert_error(client.post("/api/v1/me/password", json=wrong), 403, "bad_credentials")
    assert_error(client.post("/api/v1/me/password", json=wrong), 403, "bad_credentials")
    right = {"current_password": PASSWORD, "new_password": "a new long password"}
    assert_error(client.post("/api/v1/me/password", json=right), 429, "too_many_requests")


def test_password_changes_need_a_browser_session(api: Api) -> None:
    api.user("ann", "contractor")
    client = api.bearer("ann", ["read", "write"])
    right = {"current_password": PASSWORD, "new_password": "a new long password"}
    assert_error(client.post("/api/v1/me/password", json=right), 403, "session_required")
    session_client = api.login("ann")
    assert session_client.post("/api/v1/me/password", json=right).status_code == 200


def test_login_attempts_are_counted_across_server_processes(
    tmp_path: Path, sqlite_url: str
) -> None:
    # Two apps on one database stand for two server processes of a scaled deployment (or
    # one server before and after a restart): failures at one count at the other.
    store = tmp_path / "artifacts"  # one deployment: one artifact store
    first = build_api(tmp_path / "a", sqlite_url, login_failures_per_user=3, artifacts_dir=store)
    second = build_api(tmp_path / "b", sqlite_url, login_failures_per_user=3, artifacts_dir=store)
    first.user("ann", "contractor")
    bad = {"username": "ann", "password": "x" * 12}
    assert first.client().post("/api/v1/auth/login", json=bad).status_code == 401
    assert second.client().post("/api/v1/auth/login", json=bad).status_code == 401
    assert first.client().post("/api/v1/auth/login", json=bad).status_code == 401
    good = {"username": "ann", "password": PASSWORD}
    assert_error(second.client().post("/api/v1/auth/login", json=good), 429, "too_many_requests")
    for built in (first, second):
        built.app.state.engine.dispose()


def test_tokens_are_shown_once_scoped_and_revocable(api: Api) -> None:
    client = api.login("rita", "researcher")
    made = client.post("/api/v1/tokens", json={"name": "laptop", "scopes": ["read"], "days": 7})
    assert made.status_code == 201, made.text
    secret = made.json()["secret"]
    token_id = made.json()["token"]["id"]
    assert secret.startswith("r3d_")
    listed = client.get("/api/v1/tokens").json()
    assert [t["id"] for t in listed["items"]] == [token_id] and "secret" not in listed["items"][0]
    with api.db() as session:
        stored = session.get(ApiToken, token_id)
        assert secret not in (stored.token_hash, stored.prefix)

    bearer = TestClient(api.app, headers={"Authorization": f"Bearer {secret}"})
    me = bearer.get("/api/v1/me").json()
    assert me["via"] == "token" and me["scopes"] == ["read"] and me["csrf_token"] is None
    assert bearer.get("/api/v1/datasets").status_code == 200
    # A read-only token cannot write, even though the researcher's role could launch jobs:
    # the message blames the token's scopes.
    denied = assert_error(bearer.post("/api/v1/jobs", json={"kind": "x", "config": {}}), 403)
    assert denied["message"] == "Your token's scopes (read) do not allow 'jobs:launch'."
    assert_error(bearer.post("/api/v1/tokens", json={"scopes": ["read"]}), 403)

    assert client.delete(f"/api/v1/tokens/{token_id}").json()["revoked_at"] is not None
    assert_error(bearer.get("/api/v1/me"), 401, "unauthorized")


def test_tokens_never_grant_more_than_the_role(api: Api) -> None:
    contractor = api.login("ann", "contractor")
    refused = contractor.post("/api/v1/tokens", json={"scopes": ["jobs"]})
    assert assert_error(refused, 403, "forbidden")["details"]["allowed_scopes"] == [
        "read",
        "write",
    ]
    assert_error(contractor.post("/api/v1/tokens", json={"scopes": ["teleop:lockstep"]}), 403)
    assert_error(contractor.post("/api/v1/tokens", json={"scopes": ["root"]}), 422)
    # A researcher cannot issue a lockstep service token; an operator can.
    researcher = api.login("rita", "researcher")
    assert_error(researcher.post("/api/v1/tokens", json={"scopes": ["teleop:lockstep"]}), 403)
    operator = api.login("olga", "operator")
    made = operator.post("/api/v1/tokens", json={"scopes": ["teleop:lockstep"]})
    assert made.status_code == 201, made.text
    # Even a token with every scope stays within the contractor role.
    api.token("ann", ["read", "write", "jobs", "teleop:lockstep"])
    everything = api.bearer("ann", ["read", "write", "jobs", "teleop:lockstep"])
    denied = assert_error(everything.get("/api/v1/datasets"), 403, "forbidden")
    # No scope could help: the message names the role, not the token.
    assert denied["message"].startswith("Your role (contractor) does not allow")
    assert everything.get("/api/v1/sketch-queue/next").status_code == 204


def test_expired_tokens_are_refused(api: Api) -> None:
    api.user("rita", "researcher")
    plain = api.token("rita", ["read"])
    with api.db() as session:
        session.execute(update(ApiToken).values(expires_at=datetime.now(UTC) - timedelta(1)))
    client = TestClient(api.app, headers={"Authorization": f"Bearer {plain}"})
    assert_error(client.get("/api/v1/me"), 401)
    garbage = TestClient(api.app, headers={"Authorization": "Bearer r3d_nope"})
    assert_error(garbage.get("/api/v1/me"), 401)


def test_session_expiry(api: Api) -> None:
    client = api.login("ann", "contractor")
    with api.db() as session:
        session.execute(
            update(BrowserSession).values(expires_at=datetime.now(UTC) - timedelta(seconds=1))
        )
    assert_error(client.get("/api/v1/me"), 401)


def test_first_run_prints_a_one_time_login_link(tmp_path: Path, sqlite_url: str, capsys) -> None:  # noqa: ANN001
    api = build_api(tmp_path, sqlite_url)
    link = first_run(api.settings)
    assert link is not None and "/login?once=" in link
    assert link in capsys.readouterr().out
    assert first_run(api.settings) is None  # only on an empty database
    token = link.split("once=", 1)[1]
    page = api.client().get(f"/login?once={token}")
    assert page.status_code == 200 and 'data-page="login"' in page.text

    client = api.client()
    used = client.post("/api/v1/auth/login-link", json={"token": token})
    assert used.status_code == 200, used.text
    assert used.json()["user"]["role"] == Role.admin.value
    client.headers["X-CSRF-Token"] = used.json()["csrf_token"]
    # The link works once.
    again = api.client().post("/api/v1/auth/login-link", json={"token": token})
    assert_error(again, 401, "bad_login_link")
    # The admin has no password yet, so setting one needs no current password.
    new = {"new_password": "a much better password"}
    assert client.post("/api/v1/me/password", json=new).status_code == 200
    signed = api.client().post(
        "/api/v1/auth/login", json={"username": "admin", "password": new["new_password"]}
    )
    assert signed.status_code == 200
    wrong = client.post(
        "/api/v1/me/password", json={"current_password": "nope", "new_password": "x" * 12}
    )
    assert_error(wrong, 403, "bad_credentials")


def test_admins_manage_users_and_make_login_links(api: Api) -> None:
    admin = api.login("root", "admin")
    made = admin.post("/api/v1/users", json={"username": "cy", "role": "contractor"})
    assert made.status_code == 201, made.text
    password = made.json()["password"]
    assert password and len(password) >= 10
    user_id = made.json()["user"]["id"]
    assert (
        api.client()
        .post("/api/v1/auth/login", json={"username": "cy", "password": password})
        .status_code
        == 200
    )
    assert_error(admin.post("/api/v1/users", json={"username": "cy", "role": "admin"}), 409)
    # Names that differ only in case are one name: "CY" is refused, naming the account.
    clash = assert_error(admin.post("/api/v1/users", json={"username": "CY", "role": "admin"}), 409)
    assert "'cy' already exists" in clash["message"]
    changed = admin.patch(f"/api/v1/users/{user_id}", json={"role": "operator"})
    assert changed.json()["role"] == "operator"
    link = admin.post(f"/api/v1/users/{user_id}/login-link").json()["url"]
    token = link.split("once=", 1)[1]
    assert api.client().post("/api/v1/auth/login-link", json={"token": token}).status_code == 200
    listed = admin.get("/api/v1/users", params={"role": "operator"}).json()
    assert [u["username"] for u in listed["items"]] == ["cy"]
    # The last admin cannot demote themself.
    with api.db() as session:
        root_id = session.scalar(select(User.id).where(User.username == "root"))
    assert_error(admin.patch(f"/api/v1/users/{root_id}", json={"role": "operator"}), 409)
    actions = {
        a["action"] for a in admin.get("/api/v1/audit", params={"limit": 100}).json()["items"]
    }
    assert {"user.create", "user.update", "login_link.create", "auth.login"} <= actions
