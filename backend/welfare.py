"""Contractor welfare (the paper's ethics statement): time on task, breaks, daily hour caps.

The recording and sketching pages send a heartbeat every ``welfare_heartbeat_seconds`` while
the person is working (the page is visible and they used it recently). Each heartbeat
credits the time since the person's previous one, at most twice the interval, so a tab left
open in the background or a machine that slept adds nothing. A pause of at least
``welfare_break_gap_minutes`` counts as a break: it starts a new *stretch*, and the pages
remind the person to take a break once a stretch reaches ``welfare_break_minutes``.

Operators cap a person's daily hours (``contractor_welfare.daily_hours_cap``; unset means the
``welfare_daily_hours_cap`` setting). Over the cap, new work is refused: the sketch queue
hands out no clip and the record page does not start a session. A finished sketch is always
accepted, so nothing already done is lost. (The routes apply the cap with
``backend.api.deps.within_daily_cap``; this module knows nothing of HTTP.)
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.core.config import Settings
from backend.core.errors import ApiError
from backend.store.audit import audit
from backend.tables import ContractorWelfare, Role, WorkTime

ACTIVITIES = ("record", "sketch")


class DailyCapReached(ApiError):
    """You have worked your daily hours; new work is refused until tomorrow (UTC)."""

    status = 403
    code = "daily_cap_reached"


def day_of(moment: datetime) -> str:
    """The UTC day of a moment, as stored in ``work_time.day``."""
    return moment.astimezone(UTC).strftime("%Y-%m-%d")


@dataclass(frozen=True)
class Summary:
    """Where a person stands today."""

    day: str
    seconds_today: float
    by_activity: dict[str, float]
    cap_hours: float | None
    over_cap: bool
    stretch_seconds: float
    break_due: bool
    break_after_seconds: float
    heartbeat_seconds: float

    def as_dict(self) -> dict:
        """JSON of the summary (what the pages show)."""
        remaining = None
        if self.cap_hours is not None:
            remaining = max(0.0, self.cap_hours * 3600 - self.seconds_today)
        return {
            "day": self.day,
            "seconds_today": round(self.seconds_today, 1),
            "by_activity": {k: round(v, 1) for k, v in self.by_activity.items()},
            "cap_hours": self.cap_hours,
            "remaining_seconds": None if remaining is None else round(remaining, 1),
            "over_cap": self.over_cap,
            "stretch_seconds": round(self.stretch_seconds, 1),
            "break_due": self.break_due,
            "break_after_seconds": self.break_after_seconds,
            "heartbeat_seconds": self.heartbeat_seconds,
        }


def cap_hours(settings: Settings, row: ContractorWelfare | None) -> float | None:
    """A person's daily cap in hours (their own, else the setting); None: no cap."""
    if row is not None and row.daily_hours_cap is not None:
        return row.daily_hours_cap
    return settings.welfare_daily_hours_cap or None


def seconds_on(session: Session, *, user_id: int, day: str) -> dict[str, float]:
    """Seconds on task per activity of one person on one day."""
    rows = session.execute(
        select(WorkTime.activity, WorkTime.seconds).where(
            WorkTime.user_id == user_id, WorkTime.day == day
        )
    ).all()
    out = {a: 0.0 for a in ACTIVITIES}
    for activity, seconds in rows:
        out[activity] = out.get(activity, 0.0) + float(seconds)
    return out


def summary(
    session: Session, settings: Settings, *, user_id: int, now: datetime | None = None
) -> Summary:
    """Time on task today, the cap and the break reminder for one person."""
    now = now or datetime.now(UTC)
    day = day_of(now)
    row = session.get(ContractorWelfare, user_id)
    by_activity = seconds_on(session, user_id=user_id, day=day)
    total = sum(by_activity.values())
    cap = cap_hours(settings, row)
    stretch = 0.0
    gap = timedelta(minutes=settings.welfare_break_gap_minutes)
    if row is not None and row.stretch_started_at and row.last_active_at:
        last = row.last_active_at
        if now - last < gap:
            stretch = (last - row.stretch_started_at).total_seconds()
    break_after = settings.welfare_break_minutes * 60
    return Summary(
        day=day,
        seconds_today=total,
        by_activity=by_activity,
        cap_hours=cap,
        over_cap=cap is not None and total >= cap * 3600,
        stretch_seconds=max(0.0, stretch),
        break_due=stretch >= break_after,
        break_after_seconds=break_after,
        heartbeat_seconds=settings.welfare_heartbeat_seconds,
    )


def record_heartbeat(
    session: Session,
    settings: Settings,
    *,
    user_id: int,
    activity: str,
    now: datetime | None = None,
) -> Summary:
    """Credit the time since the person's previous heartbeat to ``activity`` today."""
    if activity not in ACTIVITIES:
        raise ValueError(f"activity must be one of {ACTIVITIES}, got {activity!r}")
    now = now or datetime.now(UTC)
    row = session.get(ContractorWelfare, user_id)
    if row is None:
        row = ContractorWelfare(user_id=user_id)
        session.add(row)
    last = row.last_active_at
    elapsed = max(0.0, (now - last).total_seconds()) if last is not None else None
    if elapsed is None or elapsed >= settings.welfare_break_gap_minutes * 60:
        # First heartbeat, or back from a break: a new stretch, and the pause is not work.
        row.stretch_started_at = now
        credit = 0.0
    else:
        credit = min(elapsed, 2 * settings.welfare_heartbeat_seconds)
    row.last_active_at = now
    day = day_of(now)
    work = session.scalar(
        select(WorkTime).where(
            WorkTime.user_id == user_id, WorkTime.day == day, WorkTime.activity == activity
        )
    )
    if work is None:
        work = WorkTime(user_id=user_id, day=day, activity=activity, seconds=0.0)
        session.add(work)
        try:
            with session.begin_nested():
                session.flush()
        except IntegrityError:  # another tab created today's row first
            work = session.scalar(
                select(WorkTime).where(
                    WorkTime.user_id == user_id, WorkTime.day == day, WorkTime.activity == activity
                )
            )
    work.seconds = float(work.seconds or 0.0) + credit
    work.updated_at = now
    session.flush()
    return summary(session, settings, user_id=user_id, now=now)


def set_cap(
    session: Session, *, user_id: int, daily_hours: float | None, set_by: int | None
) -> ContractorWelfare:
    """Set (or with None, clear) a person's daily hour cap; audited."""
    row = session.get(ContractorWelfare, user_id)
    if row is None:
        row = ContractorWelfare(user_id=user_id)
        session.add(row)
    row.daily_hours_cap = daily_hours
    row.cap_set_by = set_by
    row.cap_set_at = datetime.now(UTC)
    session.flush()
    audit(
        session,
        actor_id=set_by,
        action="welfare.cap",
        target=f"user:{user_id}",
        details={"daily_hours_cap": daily_hours},
    )
    return row


def check_daily_cap(session: Session, settings: Settings, *, user_id: int) -> None:
    """Raise :class:`DailyCapReached` if the person worked their daily hours already."""
    state = summary(session, settings, user_id=user_id)
    if state.over_cap:
        hours = state.seconds_today / 3600
        raise DailyCapReached(
            f"You have worked {hours:.1f} h today and your daily limit is {state.cap_hours:g} h. "
            "Thank you! New work opens again tomorrow (UTC); an operator can change the limit.",
            details={"seconds_today": round(state.seconds_today, 1), "cap_hours": state.cap_hours},
        )


def hours_by_user(session: Session, *, days: list[str]) -> dict[int, dict[str, dict[str, float]]]:
    """``{user_id: {day: {activity: seconds}}}`` for the given days."""
    rows = session.execute(
        select(WorkTime.user_id, WorkTime.day, WorkTime.activity, func.sum(WorkTime.seconds))
        .where(WorkTime.day.in_(days))
        .group_by(WorkTime.user_id, WorkTime.day, WorkTime.activity)
    ).all()
    out: dict[int, dict[str, dict[str, float]]] = {}
    for user_id, day, activity, seconds in rows:
        out.setdefault(user_id, {}).setdefault(day, {})[activity] = float(seconds or 0.0)
    return out


def cap_refusal(factory: Any, settings: Settings, user: Any) -> DailyCapReached | None:
    """The refusal for a contractor over their daily cap, else None (for WebSocket handshakes,
    which refuse with an HTTP response instead of raising)."""
    if user is None or user.role != Role.contractor:
        return None
    with factory() as session:
        try:
            check_daily_cap(session, settings, user_id=user.id)
        except DailyCapReached as refusal:
            return refusal
    return None
