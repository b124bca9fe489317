"""The bad-input battery and the role x route matrix, generated from /openapi.json: no
request answers 5xx, and no role reaches a route its permission table denies
(docs/reliability.md).

The matrix reads the permission each operation requires from the route itself (the
``require(Permission.X)`` / ``declares(...)`` dependency somewhere in its dependant tree,
as ``tests/backend/core/test_permissions.py`` does) and compares every role's answer with
``backend.core.permissions``: a role without the permission must get the JSON 403 that
blames the role; a role with it must not get 401/403 for a well-formed request (404, 409,
422 and the like are fine), except a 403 that blames the token's scopes when the scopes
given here (read, write, jobs) do not cover the permission."""

from __future__ import annotations

import re
from typing import Any

from fastapi.routing import APIRoute
from support.api import Api
from support.routes import declared_permissions, flat_routes

from backend.core.permissions import Permission, role_allows, token_allows
from backend.tables import Role

ROLES = ("contractor", "operator", "researcher", "admin")
SCOPES = ["read", "write", "jobs"]
BAD_PATH_IDS = ("1.0", "1e0", "-1", "99999999999", "%00", "a%00b", "%E2%80%AE1")
BAD_BODIES = (
    '{"a": 1, "a": 2}',
    '{"name": "a\\u0000"}',
    "[]",
    '"\\u0000"',
    "{" * 50 + "}" * 50,
    '{"values": [NaN]}',
)
# Ids for the matrix's state-changing requests: valid per the schema, matching no row, so
# an allowed role gets a 404/422 and nothing the matrix relies on (its users, tokens) changes.
ABSENT_ID = "2147483647"
ROLE_REFUSAL = re.compile(r"^Your role \((\w+)\) does not allow ")
SCOPE_REFUSAL = re.compile(r"^Your token's scopes \(.*\) do not allow ")


def _operations(api: Api) -> list[tuple[str, str]]:
    spec = api.client().get("/openapi.json").json()
    return [
        (method.upper(), path)
        for path, item in spec["paths"].items()
        for method in item
        if method in ("get", "post", "put", "patch", "delete")
    ]


def _concrete(path: str, value: str = "1") -> str:
    return re.sub(r"\{[^}]+\}", value, path)


def _route_permissions(api: Api) -> dict[tuple[str, str], set[Permission]]:
    """(METHOD, OpenAPI path) -> the permissions the route declares."""
    table = {}
    for route in flat_routes(api.app):
        if isinstance(getattr(route, "original_route", route), APIRoute):
            for method in route.methods - {"HEAD"}:
                table[(method, route.path_format)] = declared_permissions(route)
    return table


def _well_formed(api: Api, method: str, path: str) -> tuple[str, dict[str, str]]:
    """A URL and headers that satisfy the operation's path, query and header parameters
    (no body: a required body answers 422 after the permission check)."""
    operation = api.client().get("/openapi.json").json()["paths"][path][method.lower()]
    safe = method == "GET"
    query, headers = [], {}
    url = path
    for parameter in operation.get("parameters", []):
        schema = parameter.get("schema", {})
        if schema.get("type") == "integer":
            value = ABSENT_ID if not safe and parameter["in"] == "path" else "1"
            if "maximum" in schema and int(value) > schema["maximum"]:
                value = str(schema["maximum"])
        elif parameter["name"] == "digest":
            value = "0" * 64
        elif parameter["name"] == "run":
            value = "r0-s1"
        else:
            value = "matrix-1"
        if parameter["in"] == "path":
            url = url.replace("{" + parameter["name"] + "}", value)
        elif parameter["in"] == "query" and parameter.get("required"):
            query.append(f"{parameter['name']}={value}")
        elif parameter["in"] == "header" and parameter.get("required"):
            headers[parameter["name"]] = value
    assert "{" not in url, url
    return url + ("?" + "&".join(query) if query else ""), headers


def _error(response: Any) -> dict | None:
    """The error of the project's JSON error shape, or None if the body is not that."""
    try:
        body = response.json()
    except ValueError:
        return None
    if not isinstance(body, dict) or set(body) != {"error", "request_id"}:
        return None
    error = body["error"]
    if set(error) != {"status", "code", "message", "details"}:
        return None
    if error["status"] != response.status_code:
        return None
    return error


def _role_route_matrix(api: Api, clients: dict) -> tuple[str, list[str]]:
    permissions_of = _route_permissions(api)
    operations = _operations(api)
    undeclared = [f"{m} {p}" for m, p in operations if not permissions_of.get((m, p))]
    assert undeclared == [], f"operations with no declared permission: {undeclared}"
    # Signing out last (a bearer token survives it, but keep the order safe anyway).
    operations.sort(key=lambda op: op[1].endswith("/logout"))
    checked = denied = allowed = scope_limited = 0
    failures = []
    allowed_statuses: dict[int, int] = {}
    for method, path in operations:
        needs = permissions_of[(method, path)]
        url, headers = _well_formed(api, method, path)
        for role in ROLES:
            by_role = Permission.public in needs or any(role_allows(Role(role), p) for p in needs)
            by_token = any(token_allows(Role(role), SCOPES, p) for p in needs)
            response = clients[role].request(method, url, headers=headers)
            status, error = response.status_code, _error(response)
            message = (error or {}).get("message", "")
            checked += 1
            where = f"{role} {method} {url} (needs {' or '.join(sorted(needs))}): {status}"
            if not by_role:
                ok = (
                    status == 403
                    and error is not None
                    and error["code"] == "forbidden"
                    and ROLE_REFUSAL.match(message)
                    and ROLE_REFUSAL.match(message).group(1) == role
                    and set((error["details"] or {}).get("needs", ())) == {p.value for p in needs}
                )
                if ok:
                    denied += 1
                else:
                    failures.append(f"HOLE? {where}, expected the role's 403 {response.text[:200]}")
            elif status in (401, 403):
                if (
                    status == 403
                    and not by_token
                    and error is not None
                    and error["code"] == "forbidden"
                    and SCOPE_REFUSAL.match(message)
                ):
                    scope_limited += 1
                    allowed += 1
                else:
                    failures.append(f"{where}, expected allowed {response.text[:200]}")
            else:
                allowed += 1
                allowed_statuses[status] = allowed_statuses.get(status, 0) + 1
    line = (
        f"RELIABILITY matrix roles={len(ROLES)} routes={len(operations)} checked={checked} "
        f"denied_as_expected={denied} allowed_as_expected={allowed} "
        f"(scope_limited={scope_limited}) failed={len(failures)}\n"
        f"RELIABILITY matrix allowed answers by status {dict(sorted(allowed_statuses.items()))}"
    )
    return line, failures


def test_bad_input_battery_and_role_route_matrix(api: Api) -> None:
    api.clips(2)
    clients = {}
    for role in ROLES:
        api.user(f"u-{role}", role)
        clients[role] = api.bearer(f"u-{role}", SCOPES)
    clients["anonymous"] = api.client()
    # The matrix first, on the fresh data, with requests that change nothing it relies on.
    matrix_line, matrix_failures = _role_route_matrix(api, clients)
    print(matrix_line)
    operations = _operations(api)
    assert len(operations) > 40
    tried = failed = 0
    failures = []
    for method, path in operations:
        if method == "DELETE" or path.endswith("/logout"):
            continue  # would end the matrix's own credentials
        for who, client in clients.items():
            requests = [(_concrete(path), None)]
            requests += [(_concrete(path, bad), None) for bad in BAD_PATH_IDS if "{" in path]
            requests += [(_concrete(path) + "?x=%00", None)]
            if method in ("POST", "PUT", "PATCH"):
                requests += [(_concrete(path), body) for body in BAD_BODIES]
            for url, body in requests:
                tried += 1
                response = client.request(
                    method,
                    url,
                    content=body,
                    headers={"Content-Type": "application/json"} if body else None,
                )
                if response.status_code >= 500:
                    failed += 1
                    failures.append(f"{who} {method} {url} {body!r}: {response.status_code}")
                if (
                    who == "anonymous"
                    and response.status_code < 400
                    and not path.startswith(("/api/v1/auth", "/healthz"))
                ):
                    failed += 1
                    failures.append(f"anonymous reached {method} {url}: {response.status_code}")
    print(f"RELIABILITY battery tried={tried} failed={failed}")
    assert not matrix_failures, "role x route matrix:\n" + "\n".join(matrix_failures[:40])
    assert not failures, "\n".join(failures[:30])
