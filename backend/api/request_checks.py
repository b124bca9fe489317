"""Checks of every API request against what its route declares, in the one error shape.

- :func:`strict_query`: query strings are checked like bodies. Unknown parameters and
  repeated single values are 422: without it a misspelt filter (``?knd=reward``) is
  silently ignored and the caller gets the unfiltered list, and ``?kind=dynamics&kind=reward``
  on a single-valued filter silently keeps the last value.
- :func:`json_body`: a body sent to a route that reads JSON must say it is JSON; any other
  ``Content-Type`` is 415 (FastAPI would try to read it and answer a puzzling 422). A JSON
  object that repeats a key is 400 ``duplicate_key``: Python keeps the last value, other
  parsers (a proxy, an audit tap) the first, so they would see another request than the one
  stored.
- Both refuse a NUL character (U+0000) anywhere in the path, the query string or a JSON
  body with 400 ``nul_character``: PostgreSQL cannot store it in text, SQLite can, and the
  answer must not depend on the database (the database layer refuses it too, for the doors
  without these checks: :class:`backend.core.db.TextWithNul`).

Both are router-level dependencies reading the matched route's declared parameters (its
own and its dependencies', pagination included).
"""

from __future__ import annotations

import json
import types
import typing
from typing import Any

from fastapi import Request
from fastapi.exceptions import RequestValidationError

from backend.core.db import TextWithNul
from backend.core.errors import ApiError

_SEQUENCES = (list, tuple, set, frozenset)


def _takes_several(annotation: Any) -> bool:
    """Whether a parameter of this type takes repeated values (list[...], list[...] | None)."""
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _takes_several(typing.get_args(annotation)[0])
    if origin in (typing.Union, types.UnionType):
        return any(_takes_several(a) for a in typing.get_args(annotation))
    return origin in _SEQUENCES or annotation in _SEQUENCES


def _walk(dependant: Any, out: dict[str, bool]) -> dict[str, bool]:
    for field in dependant.query_params:
        out[field.alias] = _takes_several(field.field_info.annotation)
    for sub in dependant.dependencies:
        _walk(sub, out)
    return out


def _reads_body(dependant: Any) -> bool:
    return bool(dependant.body_params) or any(_reads_body(d) for d in dependant.dependencies)


def _declared(route: Any) -> dict[str, bool]:
    """Query parameter name -> takes several values, for one route (kept on the route)."""
    declared = getattr(route, "_request3d_query", None)
    if declared is None:
        declared = _walk(route.dependant, {})
        route._request3d_query = declared  # routes are not hashable: no lru_cache
    return declared


def _is_json(content_type: str) -> bool:
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (
        media.startswith("application/") and media.endswith("+json")
    )


class _DuplicateKey(Exception):
    pass


def _unique_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise _DuplicateKey(key)
            seen.add(key)
    return out


def _has_nul(value: Any) -> bool:
    if isinstance(value, str):
        return "\x00" in value
    if isinstance(value, dict):
        return any(_has_nul(k) or _has_nul(v) for k, v in value.items())
    if isinstance(value, list):
        return any(_has_nul(v) for v in value)
    return False


def _nul_error(where: str) -> TextWithNul:
    return TextWithNul(
        f"The {where} contains a NUL character (U+0000), which no field accepts; remove it.",
        details={"where": where},
    )


async def _check_json(request: Request) -> None:
    body = await request.body()  # read and cached by FastAPI already
    try:
        parsed = json.loads(body, object_pairs_hook=_unique_pairs)
    except _DuplicateKey as exc:
        raise ApiError(
            f"The JSON body repeats the key {exc.args[0]!r}; give each key once.",
            status=400,
            code="duplicate_key",
            details={"key": exc.args[0]},
        ) from None
    except ValueError:
        return  # not JSON: FastAPI answers 422 json_invalid
    if _has_nul(parsed):
        raise _nul_error("JSON body")


async def json_body(request: Request) -> None:
    """Refuse a body whose Content-Type is not JSON on a route that reads a JSON body, and
    JSON bodies with a repeated key or a NUL character."""
    route = request.scope.get("route")
    if request.method not in ("POST", "PUT", "PATCH") or route is None:
        return
    has_body = request.headers.get("content-length", "0") != "0" or (
        "transfer-encoding" in request.headers
    )
    if not has_body:
        return
    reads_body = getattr(route, "_request3d_reads_body", None)
    if reads_body is None:  # worked out once per route, not on every request
        reads_body = route._request3d_reads_body = _reads_body(route.dependant)
    if not reads_body:
        return
    content_type = request.headers.get("content-type", "")
    if not _is_json(content_type):
        raise ApiError(
            f"Send the body as JSON with Content-Type: application/json "
            f"(got {content_type or 'no Content-Type'}).",
            status=415,
            code="unsupported_media_type",
        )
    await _check_json(request)


def _error(name: str, value: str, message: str, kind: str) -> dict[str, Any]:
    return {"loc": ("query", name), "msg": message, "type": kind, "input": value}


def query_errors(params: Any, declared: dict[str, bool]) -> list[dict[str, Any]]:
    """The validation errors of a query string (``params``: Starlette's ``QueryParams``)
    against the parameters a route takes (name -> takes several values); the REST routes'
    rule, and the teleop WebSocket's."""
    errors = []
    for name in dict.fromkeys(params.keys()):
        values = params.getlist(name)
        if name not in declared:
            known = ", ".join(sorted(declared)) or "none"
            errors.append(
                _error(
                    name,
                    values[0],
                    f"Unknown query parameter; this route takes: {known}",
                    "extra_forbidden",
                )
            )
        elif len(values) > 1 and not declared[name]:
            errors.append(
                _error(name, values[-1], "Give this parameter once: it takes one value", "too_long")
            )
        elif any("\x00" in value for value in values):
            errors.append(_error(name, values[0], "NUL characters are not allowed", "nul"))
    return errors


async def strict_query(request: Request) -> None:
    """Refuse query parameters the route does not declare, repeats of single values, and NUL
    characters in the path or the query string."""
    if "\x00" in request.scope.get("path", ""):
        raise _nul_error("path")
    if request.query_params and any(
        "\x00" in key or "\x00" in value for key, value in request.query_params.multi_items()
    ):
        raise _nul_error("query string")
    route = request.scope.get("route")
    if route is None or not getattr(route, "dependant", None) or not request.query_params:
        return
    errors = query_errors(request.query_params, _declared(route))
    if errors:
        raise RequestValidationError(errors)
