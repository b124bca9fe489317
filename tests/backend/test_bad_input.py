"""Inputs the databases would treat differently, or that two doors would read differently,
get the same clean 4xx on SQLite and PostgreSQL (issue 26: NUL bytes, duplicate JSON keys,
path ids that are not integers)."""

from __future__ import annotations

import pytest
from support.api import Api, assert_error


@pytest.mark.parametrize(
    "body",
    [
        '{"username": "a\\u0000b", "password": "x"}',
        '{"username": "ann", "password": "x\\u0000"}',
    ],
)
def test_nul_in_a_login_body_is_a_clean_400(api: Api, body: str) -> None:
    response = api.client().post(
        "/api/v1/auth/login", content=body, headers={"Content-Type": "application/json"}
    )
    error = assert_error(response, 400, "nul_character")
    assert "NUL" in error["message"]


@pytest.mark.parametrize(
    "url",
    [
        "/api/v1/audit?action=%00",
        "/api/v1/audit?target=a%00b",
        "/api/v1/demonstrations?variant=%00",
        "/api/v1/audit?action=ok&target=%00",
        "/api/v1/clips/1%00",
    ],
)
def test_nul_in_a_query_or_path_is_a_clean_400(api: Api, url: str) -> None:
    api.user("root", "admin")
    client = api.bearer("root", ["read", "write"])
    response = client.get(url)
    assert response.status_code in (400, 404), response.text
    assert_error(response, response.status_code)
    if response.status_code == 400:
        assert response.json()["error"]["code"] == "nul_character"


def test_nul_in_a_json_body_anywhere_is_a_clean_400(api: Api) -> None:
    api.user("olga", "operator")
    client = api.bearer("olga", ["read", "write"])
    body = '{"name": "ok", "description": "", "filters": {"variants": ["a\\u0000"]}}'
    response = client.post(
        "/api/v1/datasets", content=body, headers={"Content-Type": "application/json"}
    )
    assert_error(response, 400, "nul_character")


def test_the_database_layer_refuses_nul_that_got_past_the_request_checks(api: Api) -> None:
    # The last line of defence for doors with no request checks (the CLI, WebSocket fields,
    # job output): the same error on both databases instead of PostgreSQL's DataError.
    from backend.core.db import TextWithNul
    from backend.store.audit import audit

    with pytest.raises(TextWithNul):
        with api.db() as session:
            audit(session, actor_id=None, action="test", target="a\0b")
            session.flush()


def test_duplicate_json_keys_are_refused(sqlite_api: Api) -> None:
    api = sqlite_api
    (clip_id,) = api.clips(1, length=50)
    ann = api.login("ann", "contractor")
    lease = ann.get("/api/v1/sketch-queue/next")
    assert lease.status_code == 200, lease.text
    values = ",".join(["0.5"] * 50)
    body = f'{{"values": [0.1], "values": [{values}]}}'
    response = ann.post(
        f"/api/v1/clips/{clip_id}/sketches",
        content=body,
        headers={"Content-Type": "application/json", "Idempotency-Key": "dup"},
    )
    error = assert_error(response, 400, "duplicate_key")
    assert "values" in error["message"]
    # Nested objects too.
    nested = '{"name": "d", "filters": {"safe_only": true, "safe_only": false}}'
    olga = api.login("olga", "operator")
    response = olga.post(
        "/api/v1/datasets", content=nested, headers={"Content-Type": "application/json"}
    )
    assert_error(response, 400, "duplicate_key")


@pytest.mark.parametrize("raw", ["1.0", "1e0", "+1", " 1", "0x1", "01.0"])
def test_path_ids_must_be_integers(sqlite_api: Api, raw: str) -> None:
    api = sqlite_api
    api.clips(1, length=50)
    ann = api.login("ann", "contractor")
    assert ann.get("/api/v1/sketch-queue/next").json()["clip_id"] == 1
    response = ann.post(
        f"/api/v1/clips/{raw}/sketches",
        json={"values": [0.0] * 50},
        headers={"Idempotency-Key": "k"},
    )
    assert_error(response, 422, "validation_error")
    assert ann.get("/api/v1/clips/1").status_code == 200
    assert_error(ann.get(f"/api/v1/clips/{raw}"), 422, "validation_error")
