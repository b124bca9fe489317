"""The one error shape (pinned), request limits, unknown fields, the append-only audit log,
and what /healthz and the dashboard say about the code they run."""

from __future__ import annotations

from pathlib import Path

import fastapi
import fastapi.routing
import pytest
from fastapi.testclient import TestClient
from pydantic import BaseModel
from sqlalchemy import delete, select, update
from support.api import Api, assert_error

from backend.store.demonstrations import store_demonstration
from backend.tables import AuditEntry, ImmutableRowError, Sketch, User


def test_the_error_shape_is_pinned(sqlite_api: Api) -> None:
    client = sqlite_api.client()
    response = client.get("/api/v1/me", headers={"X-Request-ID": "req-123"})
    # Exactly this body, key for key: clients and the frontend rely on it.
    assert response.status_code == 401
    assert response.json() == {
        "error": {
            "status": 401,
            "code": "unauthorized",
            "message": "Sign in (POST /api/v1/auth/login) or send Authorization: Bearer <token>.",
            "details": None,
        },
        "request_id": "req-123",
    }
    assert response.headers["x-request-id"] == "req-123"
    assert response.headers["content-type"] == "application/json"


def test_every_kind_of_error_uses_the_shape(sqlite_api: Api) -> None:
    api = sqlite_api
    router = fastapi.APIRouter()

    @router.get("/boom", include_in_schema=False)
    def boom() -> None:
        """Fail."""
        raise RuntimeError("kaboom")

    api.app.include_router(router)
    client = TestClient(api.app, raise_server_exceptions=False)
    olga = api.login("olga", "operator")
    assert_error(client.get("/no/such/page"), 404, "not_found")
    # A browser that mistypes an address gets the HTML error page; the API stays JSON for it.
    html = {"Accept": "text/html,application/xhtml+xml"}
    page = client.get("/no/such/page", headers=html)
    assert page.status_code == 404 and page.headers["content-type"].startswith("text/html")
    assert "Not Found" in page.text and 'data-page="error"' in page.text
    assert_error(client.get("/api/v1/no/such/thing", headers=html), 404, "not_found")
    assert_error(client.put("/healthz"), 405, "method_not_allowed")
    assert_error(client.get("/api/v1/me"), 401, "unauthorized")
    assert_error(api.login("ann", "contractor").get("/api/v1/datasets"), 403, "forbidden")
    assert_error(olga.get("/api/v1/datasets/77"), 404, "not_found")
    error = assert_error(olga.post("/api/v1/rounds", json={"objective": "random"}), 422)
    assert error["code"] == "validation_error"
    assert error["details"][0]["loc"] == ["body", "n_clips"]
    assert_error(olga.get("/api/v1/datasets/not-a-number"), 422, "validation_error")
    internal = assert_error(client.get("/boom"), 500, "internal_error")
    assert "kaboom" not in internal["message"]  # no internals leak


def test_request_bodies_over_the_limit_get_413(sqlite_api: Api) -> None:
    olga = sqlite_api.login("olga", "operator")
    limit = sqlite_api.settings.max_body_bytes
    big = {"objective": "random", "n_clips": 1, "notes": "x" * (limit + 10)}
    error = assert_error(olga.post("/api/v1/rounds", json=big), 413, "payload_too_large")
    assert error["details"] == {"max_bytes": limit}

    def chunks():  # noqa: ANN202
        # No Content-Length: the limit is enforced while the body streams in.
        yield b'{"objective": "random", "n_clips": 1, "notes": "'
        for _ in range(limit // 65536 + 2):
            yield b"x" * 65536
        yield b'"}'

    streamed = olga.post(
        "/api/v1/rounds", content=chunks(), headers={"Content-Type": "application/json"}
    )
    assert_error(streamed, 413, "payload_too_large")
    assert olga.get("/api/v1/rounds").json()["total"] == 0


def _body_models(app: fastapi.FastAPI) -> list[type[BaseModel]]:
    models = []
    for route in fastapi.routing.iter_route_contexts(app.routes):
        body = getattr(route, "body_field", None)
        if body is not None and isinstance(body.field_info.annotation, type):
            models.append(body.field_info.annotation)
    return models


def test_every_request_body_rejects_unknown_fields(sqlite_api: Api) -> None:
    models = _body_models(sqlite_api.app)
    assert len(models) >= 10
    lax = []
    stack = list(models)
    seen: set[type] = set()
    while stack:
        model = stack.pop()
        if model in seen or not (isinstance(model, type) and issubclass(model, BaseModel)):
            continue
        seen.add(model)
        if model.model_config.get("extra") != "forbid":
            lax.append(model.__qualname__)
        for field in model.model_fields.values():
            if isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel):
                stack.append(field.annotation)
    assert lax == [], f"request bodies that accept unknown fields: {lax}"


def test_query_strings_are_checked_like_bodies(sqlite_api: Api) -> None:
    olga = sqlite_api.login("olga", "operator")
    # A misspelt filter is refused (naming what the route takes), never ignored.
    error = assert_error(olga.get("/api/v1/models", params={"knd": "reward"}), 422)
    assert error["code"] == "validation_error"
    assert error["details"][0]["loc"] == ["query", "knd"]
    assert "kind, limit, offset, source_dataset_id" in error["message"]
    # A single-valued filter given twice is refused, not silently the last one.
    twice = olga.get("/api/v1/evaluations?policy=random&policy=mpc")
    assert assert_error(twice, 422)["details"][0]["loc"] == ["query", "policy"]
    assert_error(olga.get("/api/v1/models?limit=5&limit=6"), 422)
    # A body that is not JSON says so with 415, before anything reads it.
    form = olga.post(
        "/api/v1/rounds",
        content="objective=random",
        headers={"Content-Type": "application/x-www-form-urlencoded"},
    )
    assert assert_error(form, 415)["code"] == "unsupported_media_type"
    assert "application/x-www-form-urlencoded" in form.json()["error"]["message"]
    bare = olga.post(
        "/api/v1/rounds", content=b'{"objective": "random"}', headers={"Content-Type": ""}
    )
    assert_error(bare, 415)
    assert olga.post("/api/v1/rounds", json={"objective": "random"}).status_code == 422
    # Filters that take several values still do.
    several = olga.get("/api/v1/jobs?status=queued&status=running&kind=train_reward")
    assert several.status_code == 200, several.text
    assert olga.get("/api/v1/demonstrations?variant=cliff-small&limit=5").status_code == 200


def test_the_audit_log_is_append_only(api: Api) -> None:
    admin = api.login("root", "admin")
    made = admin.post("/api/v1/users", json={"username": "cy", "role": "contractor"})
    entries = admin.get("/api/v1/audit", params={"action": "user.create"}).json()["items"]
    (entry,) = [e for e in entries if e["target"] == f"user:{made.json()['user']['id']}"]
    with api.db() as session:
        root_id = session.scalar(select(User.id).where(User.username == "root"))
    assert entry["user_id"] == root_id
    assert entry["request_id"] == made.headers["x-request-id"]
    assert entry["at"].endswith("+00:00")
    # No route changes the log.
    for method in ("post", "put", "patch", "delete"):
        assert admin.request(method, "/api/v1/audit").status_code == 405
        assert admin.request(method, f"/api/v1/audit/{entry['id']}").status_code in (404, 405)
    # Nor can code, through the ORM or bulk statements.
    with pytest.raises(ImmutableRowError), api.db() as session:
        session.get(AuditEntry, entry["id"]).action = "forged"
    with pytest.raises(ImmutableRowError), api.db() as session:
        session.delete(session.get(AuditEntry, entry["id"]))
    with pytest.raises(ImmutableRowError), api.db() as session:
        session.execute(update(AuditEntry).values(action="forged"))
    with pytest.raises(ImmutableRowError), api.db() as session:
        session.execute(delete(AuditEntry))
    with pytest.raises(ImmutableRowError), api.db() as session:
        session.execute(update(Sketch).values(values=[]))
    after = admin.get("/api/v1/audit", params={"limit": 500}).json()
    assert any(e["id"] == entry["id"] and e["action"] == "user.create" for e in after["items"])


def test_every_change_is_audited(sqlite_api: Api) -> None:
    api = sqlite_api
    (clip_id,) = api.clips(1)
    ann = api.login("ann", "contractor")
    lease = ann.get("/api/v1/sketch-queue/next").json()
    ann.post(f"/api/v1/sketch-queue/{lease['id']}/renew")
    ann.post(
        f"/api/v1/clips/{clip_id}/sketches",
        json={"values": [0.0] * 50},
        headers={"Idempotency-Key": "a"},
    )
    made = ann.post("/api/v1/tokens", json={"scopes": ["read"]}).json()
    ann.delete(f"/api/v1/tokens/{made['token']['id']}")
    ann.post(
        "/api/v1/me/password",
        json={
            "current_password": "correct horse battery staple",
            "new_password": "another long password",
        },
    )
    ann.post("/api/v1/auth/logout")
    with api.db() as session:
        ann_id = session.scalar(select(User.id).where(User.username == "ann"))
        rows = session.scalars(select(AuditEntry).where(AuditEntry.user_id == ann_id)).all()
    actions = [r.action for r in rows]
    assert actions == [
        "auth.login",
        "assignment.create",
        "assignment.renew",
        "sketch.create",
        "token.create",
        "token.revoke",
        "user.password",
        "auth.logout",
    ]
    assert all(r.request_id for r in rows)


def test_an_empty_episode_can_be_stored(sqlite_api: Api) -> None:
    api = sqlite_api
    user = api.user("ann", "contractor")
    with api.db() as session:
        demo = store_demonstration(
            session,
            store=api.store,
            contractor_id=user.id,
            variant="cliff-edge",
            seed=1,
            actions=[],
            infos=[{"step": 0}],
            frames_artifact=api.store.put_frames(api.frames(1)),
            incomplete=True,
        )
        assert (demo.length, demo.noop_count, demo.incomplete) == (0, 0, True)
    with pytest.raises(ValueError, match="within"), api.db() as session:
        store_demonstration(
            session,
            store=api.store,
            contractor_id=user.id,
            variant="cliff-edge",
            seed=1,
            actions=[[2.0, 0.0]],
            infos=[{}],
            frames_artifact=api.store.put_frames(api.frames(2)),
            incomplete=False,
        )


def test_healthz_and_dashboard_say_when_the_code_on_disk_changed(
    sqlite_api: Api, tmp_path: Path
) -> None:
    from backend.jobs.code_stamp import CodeWatch

    olga = sqlite_api.login("olga", "operator")
    ann = sqlite_api.login("ann", "contractor")
    assert olga.get("/healthz").json()["code_current"] is True
    assert "data-code-changed" not in olga.get("/admin").text
    # The server's own watch, pointed at a folder this test may edit.
    (tmp_path / "code").mkdir()
    (tmp_path / "code" / "kind.py").write_text("x = 1\n")
    sqlite_api.app.state.code_watch = CodeWatch([tmp_path / "code"])
    (tmp_path / "code" / "kind.py").write_text("x = 2\n")
    assert olga.get("/healthz").json()["code_current"] is False
    for page in ("/admin", "/admin/jobs"):
        assert "restart the server" in olga.get(page).text, page
    admin = sqlite_api.login("ada", "admin")
    assert "restart the server" in admin.get("/admin/users").text
    assert "data-code-changed" not in ann.get("/").text  # contractors are not told
