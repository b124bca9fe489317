"""Role x route matrix: every route declares a permission, and every role gets exactly that.

The matrix is computed from ``app.routes`` and the permission table, so a new route without
``require(...)`` fails ``test_every_route_declares_a_permission``, and a route whose handler
lets the wrong roles through fails ``test_role_route_matrix``.
"""

from __future__ import annotations

import re

import fastapi
import fastapi.routing
import pytest
from fastapi.routing import APIRoute, APIWebSocketRoute
from starlette.routing import Mount, Route
from support.api import Api
from support.routes import declared_permissions, flat_routes

from backend.core.permissions import (
    ROLE_PERMISSIONS,
    SCOPE_PERMISSIONS,
    Permission,
    role_allows,
    scopes_for_role,
    token_allows,
)
from backend.tables import Role

# Framework routes that are public by design: the OpenAPI schema, static files (the API
# reference pages themselves are routes of backend.api_docs that declare Permission.public).
FRAMEWORK_PUBLIC = {"/openapi.json", "/static", "/static/api-docs"}


def _routes(api: Api) -> list:
    routes = []
    for route in flat_routes(api.app):
        original = getattr(route, "original_route", route)
        if isinstance(original, APIRoute | APIWebSocketRoute):
            routes.append(route)
        elif isinstance(original, Route | Mount):
            assert route.path in FRAMEWORK_PUBLIC, f"unexpected non-API route {route.path}"
        else:
            raise AssertionError(f"unknown route type {type(original)} at {route.path}")
    return routes


def test_every_route_declares_a_permission(sqlite_api: Api) -> None:
    missing = [
        f"{sorted(getattr(r, 'methods', None) or ['WS'])} {r.path}"
        for r in _routes(sqlite_api)
        if not declared_permissions(r)
    ]
    assert missing == [], f"routes without require(Permission...): {missing}"


def _path(route) -> str:  # noqa: ANN001
    def fill(match: re.Match[str]) -> str:
        return "0" * 64 if match.group(1) == "digest" else "1"

    return re.sub(r"\{(\w+)(?::\w+)?\}", fill, route.path)


def _expected(role: Role | None, permissions: set[Permission]) -> bool:
    if Permission.public in permissions:
        return True
    return role is not None and any(role_allows(role, p) for p in permissions)


def test_role_route_matrix(api: Api) -> None:
    clients = {None: api.client()}
    for role in Role:
        clients[role] = api.login(f"user-{role.value}", role)
    requests = []
    for route in _routes(api):
        if isinstance(getattr(route, "original_route", route), APIWebSocketRoute):
            continue  # declared (test above); WebSocket handshakes are tested by their owners
        for method in sorted(route.methods - {"HEAD"}):
            requests.append((method, _path(route), declared_permissions(route)))
    # Signing out last, so the sessions live through the whole matrix.
    requests.sort(key=lambda r: r[1] == "/api/v1/auth/logout")
    assert len(requests) > 40
    wrong = []
    for method, path, permissions in requests:
        for role, client in clients.items():
            status = client.request(method, path).status_code
            allowed = status not in (401, 403)
            if allowed != _expected(role, permissions):
                expected = "allow" if _expected(role, permissions) else "deny"
                wrong.append(f"{method} {path} as {role}: {status}, expected {expected}")
            if not allowed:
                assert status == (401 if role is None else 403), (method, path, role, status)
    assert wrong == [], "\n".join(wrong)


def test_permission_table_shape() -> None:
    assert set(ROLE_PERMISSIONS) == set(Role)
    assert ROLE_PERMISSIONS[Role.admin] == frozenset(Permission)
    for role in Role:
        assert Permission.public in ROLE_PERMISSIONS[role]
    # Contractors never read other people's data.
    contractor = ROLE_PERMISSIONS[Role.contractor]
    assert not {Permission.sketches_read, Permission.clips_read, Permission.audit_read} & contractor
    # Researchers read everything but change nothing except launching jobs.
    researcher = ROLE_PERMISSIONS[Role.researcher]
    assert Permission.jobs_launch in researcher and Permission.datasets_write not in researcher


@pytest.mark.parametrize("role", list(Role))
def test_tokens_never_exceed_the_role(role: Role) -> None:
    every_scope = list(SCOPE_PERMISSIONS)
    for permission in Permission:
        if token_allows(role, every_scope, permission):
            assert role_allows(role, permission), (role, permission)
    assert ("teleop:lockstep" in scopes_for_role(role)) == (role in (Role.operator, Role.admin))


def test_the_check_catches_an_undeclared_route(sqlite_api: Api) -> None:
    router = fastapi.APIRouter(prefix="/api/v1")

    @router.get("/forgotten")
    def forgotten() -> dict:
        """A route someone forgot to protect."""
        return {}

    sqlite_api.app.include_router(router)
    undeclared = [r.path for r in _routes(sqlite_api) if not declared_permissions(r)]
    assert "/api/v1/forgotten" in undeclared
