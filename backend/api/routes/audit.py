"""The append-only audit log (read only: there is no route that changes it)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query
from sqlalchemy import select

from backend.api.deps import Pagination, SessionDep, paginate, require
from backend.api.schemas import IdQuery, Out, Page, UtcDatetime
from backend.core.permissions import Permission
from backend.tables import AuditEntry

router = APIRouter(prefix="/audit", tags=["audit"])


class AuditOut(Out):
    """One change: who, what, when, in which request."""

    id: int
    at: UtcDatetime
    user_id: int | None
    action: str
    target: str | None
    request_id: str | None
    details: dict[str, Any]


@router.get(
    "", response_model=Page[AuditOut], dependencies=[Depends(require(Permission.audit_read))]
)
def list_audit(
    session: SessionDep,
    page: Pagination,
    action: Annotated[str | None, Query(max_length=64, description="Only this action.")] = None,
    user_id: IdQuery = None,
    target: Annotated[str | None, Query(max_length=128, description="e.g. clip:7")] = None,
) -> Page[AuditOut]:
    """List audit entries, newest first."""
    query = select(AuditEntry)
    if action is not None:
        query = query.where(AuditEntry.action == action)
    if user_id is not None:
        query = query.where(AuditEntry.user_id == user_id)
    if target is not None:
        query = query.where(AuditEntry.target == target)
    return Page(
        **paginate(session, query.order_by(AuditEntry.id.desc()), page, AuditOut.model_validate)
    )
