"""Contractor welfare: heartbeats from the task pages, one's own time on task, daily caps."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends
from pydantic import Field
from sqlalchemy import func, select

from backend import welfare
from backend.api.deps import Principal, SessionDep, SettingsDep, get_or_404, require
from backend.api.schemas import Body, IdPath, Out
from backend.core.permissions import Permission
from backend.tables import ContractorWelfare, Demonstration, Role, Sketch, User

router = APIRouter(prefix="/welfare", tags=["welfare"])

Worker = Annotated[Principal, Depends(require(Permission.demonstrations_record, Permission.sketch))]
Manager = Annotated[Principal, Depends(require(Permission.welfare_manage))]

HISTORY_DAYS = 7


class Heartbeat(Body):
    """I am working on this right now."""

    activity: Literal["record", "sketch"]


class WelfareOut(Out):
    """Your time on task today, your daily limit and whether a break is due."""

    day: str
    seconds_today: float
    by_activity: dict[str, float]
    cap_hours: float | None
    remaining_seconds: float | None
    over_cap: bool
    stretch_seconds: float
    break_due: bool
    break_after_seconds: float
    heartbeat_seconds: float


class CapBody(Body):
    """A person's daily hour cap; null restores the default (the setting)."""

    daily_hours: float | None = Field(None, gt=0, le=24, allow_inf_nan=False)


class ContractorOut(Out):
    """One person's recent time on task and output."""

    user_id: int
    username: str
    role: Role
    is_active: bool
    seconds_today: float
    by_activity_today: dict[str, float]
    seconds_by_day: dict[str, float]
    cap_hours: float | None
    own_cap: bool
    demonstrations_today: int
    sketches_today: int
    last_active_at: str | None


@router.post("/heartbeat", response_model=WelfareOut)
def heartbeat(
    body: Heartbeat, session: SessionDep, settings: SettingsDep, who: Worker
) -> dict[str, Any]:
    """Report that you are recording or sketching now (the task pages call this)."""
    assert who.user_id is not None
    state = welfare.record_heartbeat(session, settings, user_id=who.user_id, activity=body.activity)
    session.commit()
    return state.as_dict()


@router.get("/me", response_model=WelfareOut)
def my_welfare(
    session: SessionDep,
    settings: SettingsDep,
    who: Annotated[Principal, Depends(require(Permission.me))],
) -> dict[str, Any]:
    """Your time on task today, your daily limit and whether a break is due."""
    assert who.user_id is not None
    return welfare.summary(session, settings, user_id=who.user_id).as_dict()


def _start_of_day(now: datetime) -> datetime:
    return now.astimezone(UTC).replace(hour=0, minute=0, second=0, microsecond=0)


def _counts_since(
    session: SessionDep, table: type[Demonstration | Sketch], since: datetime
) -> dict[int, int]:
    """Rows of ``table`` made since ``since``, per contractor."""
    return dict(
        session.execute(
            select(table.contractor_id, func.count())
            .where(table.created_at >= since)
            .group_by(table.contractor_id)
        ).all()
    )


@router.get("/contractors", response_model=list[ContractorOut])
def list_contractors(session: SessionDep, settings: SettingsDep, who: Manager) -> list[dict]:
    """Everyone who records or sketches: time on task today and this week, caps, output."""
    now = datetime.now(UTC)
    days = [welfare.day_of(now - timedelta(days=i)) for i in range(HISTORY_DAYS)]
    hours = welfare.hours_by_user(session, days=days)
    since = _start_of_day(now)
    demos = _counts_since(session, Demonstration, since)
    sketches = _counts_since(session, Sketch, since)
    rows = {r.user_id: r for r in session.scalars(select(ContractorWelfare))}
    users = session.scalars(
        select(User)
        .where((User.role == Role.contractor) | User.id.in_(list(hours) or [-1]))
        .order_by(User.username)
    )
    out = []
    for user in users:
        per_day = hours.get(user.id, {})
        today = per_day.get(days[0], {})
        row = rows.get(user.id)
        last = row.last_active_at if row else None
        out.append(
            {
                "user_id": user.id,
                "username": user.username,
                "role": user.role,
                "is_active": user.is_active,
                "seconds_today": round(sum(today.values()), 1),
                "by_activity_today": {a: round(today.get(a, 0.0), 1) for a in welfare.ACTIVITIES},
                "seconds_by_day": {d: round(sum(per_day.get(d, {}).values()), 1) for d in days},
                "cap_hours": welfare.cap_hours(settings, row),
                "own_cap": bool(row and row.daily_hours_cap is not None),
                "demonstrations_today": int(demos.get(user.id, 0)),
                "sketches_today": int(sketches.get(user.id, 0)),
                "last_active_at": last.isoformat() if last else None,
            }
        )
    return out


@router.put("/contractors/{user_id}/cap", response_model=ContractorOut)
def set_cap(
    user_id: IdPath, body: CapBody, session: SessionDep, settings: SettingsDep, who: Manager
) -> dict:
    """Cap a person's daily hours on task (null: back to the default)."""
    user = get_or_404(session, User, user_id, "user")
    welfare.set_cap(session, user_id=user_id, daily_hours=body.daily_hours, set_by=who.user_id)
    session.commit()
    for row in list_contractors(session, settings, who):
        if row["user_id"] == user_id:
            return row
    state = welfare.summary(session, settings, user_id=user_id)
    return {
        "user_id": user.id,
        "username": user.username,
        "role": user.role,
        "is_active": user.is_active,
        "seconds_today": state.seconds_today,
        "by_activity_today": state.by_activity,
        "seconds_by_day": {},
        "cap_hours": state.cap_hours,
        "own_cap": body.daily_hours is not None,
        "demonstrations_today": 0,
        "sketches_today": 0,
        "last_active_at": None,
    }
