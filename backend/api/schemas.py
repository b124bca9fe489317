"""Request and response bodies shared by several routes."""

from __future__ import annotations

import re
from datetime import datetime
from typing import Annotated, Any, Generic, TypeVar

from fastapi import Path, Query
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, PlainSerializer

from backend.core.errors import ErrorResponse
from backend.tables import Role, as_utc


def _utc(value: datetime) -> str:
    # Always answer with an explicit offset, whatever the value's source.
    return as_utc(value).isoformat()


T = TypeVar("T")

MAX_ID = 2**31 - 1
"""Largest row id (32-bit INTEGER on PostgreSQL); larger ids in requests are a 422, not a 500."""
DbId = Annotated[int, Field(ge=1, le=MAX_ID)]
"""A row id in a request body."""
_DIGITS = re.compile(r"[0-9]{1,10}")


def _whole_number(value: Any) -> Any:
    # Pydantic's lax mode reads "1.0" and "1e0" as 1: then /clips/1.0 would be clip 1 to the
    # API and something else to a cache or a log reader. Ids in URLs are digits only.
    if isinstance(value, str) and not _DIGITS.fullmatch(value):
        raise ValueError("must be a whole number written in digits, like 7")
    return value


# Path/Query first: after a validator, FastAPI publishes the bounds as non-standard "ge"/"le"
# keys in /openapi.json instead of "minimum"/"maximum" (clients could not see the limit).
IdPath = Annotated[
    int, Path(ge=1, le=MAX_ID, description="Row id."), BeforeValidator(_whole_number)
]
"""A row id in the URL path."""
IdQuery = Annotated[int | None, Query(ge=1, le=MAX_ID), BeforeValidator(_whole_number)]
"""An optional row id filter in the query string."""
IdListQuery = Annotated[list[DbId] | None, Query(max_length=1000)]
"""An optional list of row ids in the query string (repeat the parameter)."""

UtcDatetime = Annotated[datetime, PlainSerializer(_utc, return_type=str)]


class Body(BaseModel):
    """Base of every request body: unknown fields are an error, not silently dropped."""

    model_config = ConfigDict(extra="forbid")


class Out(BaseModel):
    """Base of response bodies read from table rows."""

    model_config = ConfigDict(from_attributes=True)


class Page(BaseModel, Generic[T]):
    """One page of a list: ``items``, the ``total`` matching, and where the page starts."""

    items: list[T]
    total: int
    limit: int
    offset: int


class UserOut(Out):
    """A user account as the API shows it."""

    id: int
    username: str
    role: Role
    is_active: bool
    created_at: UtcDatetime


Json = dict[str, Any]

ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": description}
    for code, description in {
        400: "Bad request",
        401: "Not signed in, or the token is invalid, expired or revoked",
        403: "Signed in, but not allowed (role, token scope or CSRF token)",
        404: "Not found (or not visible to you)",
        409: "Conflicts with the current state",
        413: "Request body too large",
        415: "The body is not JSON (send Content-Type: application/json)",
        422: "Invalid request (body, query or path)",
        429: "Too many requests; see Retry-After",
        503: "Busy (the learned models of the dashboard, teleop capacity); see Retry-After",
    }.items()
}
"""Documented on every API route, so the OpenAPI schema says what errors look like."""
