"""The audit log every change writes, and the checks the stores share."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, TypeVar

from sqlalchemy.orm import Session

from backend.artifacts import HASH_PATTERN
from backend.tables import AuditEntry

Row = TypeVar("Row")


def utcnow() -> datetime:
    """The time a change is stamped with (timezone-aware UTC)."""
    return datetime.now(UTC)


def audit(
    session: Session,
    *,
    actor_id: int | None,
    action: str,
    target: str | None = None,
    details: dict[str, Any] | None = None,
) -> AuditEntry:
    """Append one audit entry (the request id comes from ``session.info``)."""
    entry = AuditEntry(user_id=actor_id, action=action, target=target, details=details or {})
    session.add(entry)
    return entry


def add_audited(
    session: Session,
    row: Row,
    *,
    actor_id: int | None,
    action: str,
    target: str,
    details: dict[str, Any],
) -> Row:
    """Add ``row``, flush it (so it has its id) and audit the change to ``<target>:<id>``."""
    session.add(row)
    session.flush()
    audit(session, actor_id=actor_id, action=action, target=f"{target}:{row.id}", details=details)
    return row


def check_hash(value: str, what: str) -> None:
    """Refuse ``value`` unless it is an artifact store hash (``what`` names it)."""
    if not isinstance(value, str) or not HASH_PATTERN.fullmatch(value):
        raise ValueError(f"{what} must be a SHA-256 hex digest from the artifact store: {value!r}")
