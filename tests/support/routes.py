"""The app's routes and the permissions they declare, read from ``app.routes``: shared by the
role x route matrix (``tests/backend/core/test_permissions.py``) and the bad-input battery
(``tests/reliability/test_bad_input_battery.py``)."""

from __future__ import annotations

from typing import Any

import fastapi.routing

from backend.core.permissions import Permission


def declared_permissions(route: Any) -> set[Permission]:
    """Every permission a route's dependency tree requires via ``require(...)``/``declares``."""
    found: set[Permission] = set()
    stack = [route.dependant]
    while stack:
        dependant = stack.pop()
        found.update(getattr(dependant.call, "permissions", ()))
        stack.extend(dependant.dependencies)
    return found


def flat_routes(app: Any) -> list:
    """Every route of the app, included routers flattened.

    FastAPI >= 0.16x keeps included routers lazily; ``iter_route_contexts`` flattens them
    with the prefixes and router-level dependencies applied.
    """
    iterate = getattr(fastapi.routing, "iter_route_contexts", None)
    return list(iterate(app.routes)) if iterate else list(app.routes)
