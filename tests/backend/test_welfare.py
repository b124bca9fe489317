"""backend/welfare.py on a real database: what a heartbeat credits, when a break starts and is
due, UTC days, the daily hour cap (the setting, a person's own, its audit) and its refusals.

The routes that call these (``/api/v1/welfare``, the sketch queue, the teleop handshake) are
tested through the browser in ``tests/frontend``; here the rules are pinned one by one, with
explicit times instead of the clock wherever the function takes one.
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker
from support import PASSWORD
from support.api import make_settings

from backend import welfare
from backend.accounts import create_user
from backend.core.config import Settings
from backend.core.db import transaction
from backend.tables import AuditEntry, ContractorWelfare, Role, User, WorkTime

HEARTBEAT = 10.0  # seconds between a page's reports
BREAK_MINUTES = 1.0  # a reminder after a minute of work...
GAP_MINUTES = 0.5  # ...unless a pause of 30 s came in between
CAP_HOURS = 2.0
NOON = datetime(2026, 3, 4, 12, 0, tzinfo=UTC)


@pytest.fixture
def settings(tmp_path: Path, database_url: str) -> Settings:
    return make_settings(
        tmp_path / "data",
        database_url,
        welfare_heartbeat_seconds=HEARTBEAT,
        welfare_break_minutes=BREAK_MINUTES,
        welfare_break_gap_minutes=GAP_MINUTES,
        welfare_daily_hours_cap=CAP_HOURS,
    )


def _user(sessions: sessionmaker[Session], name: str, role: Role = Role.contractor) -> User:
    with transaction(sessions) as s:
        user = create_user(s, username=name, role=role, password=PASSWORD)
        s.flush()
        s.expunge(user)
    return user


def _beat(
    sessions: sessionmaker[Session],
    settings: Settings,
    user: User,
    at: datetime,
    activity: str = "sketch",
) -> welfare.Summary:
    with transaction(sessions) as s:
        return welfare.record_heartbeat(s, settings, user_id=user.id, activity=activity, now=at)


def _summary(
    sessions: sessionmaker[Session], settings: Settings, user: User, at: datetime
) -> welfare.Summary:
    with sessions() as s:
        return welfare.summary(s, settings, user_id=user.id, now=at)


def test_a_heartbeat_credits_the_time_since_the_last_one_at_most_twice_the_interval(
    sessions: sessionmaker[Session], settings: Settings
) -> None:
    ann = _user(sessions, "ann")
    first = _beat(sessions, settings, ann, NOON)
    assert first.seconds_today == 0.0  # the first heartbeat of a stretch is not work yet
    assert first.day == "2026-03-04"
    assert _beat(sessions, settings, ann, NOON + timedelta(seconds=7)).seconds_today == 7.0
    # 25 s without a report (a slow tab, under the 30 s break gap): only 2 x 10 s count.
    later = _beat(sessions, settings, ann, NOON + timedelta(seconds=32))
    assert later.seconds_today == pytest.approx(7.0 + 2 * HEARTBEAT)
    assert later.by_activity == {"record": 0.0, "sketch": pytest.approx(27.0)}
    # A heartbeat with a clock behind the last one credits nothing rather than subtracting.
    back = _beat(sessions, settings, ann, NOON + timedelta(seconds=30))
    assert back.seconds_today == pytest.approx(27.0)
    with sessions() as s:
        rows = s.scalars(select(WorkTime).where(WorkTime.user_id == ann.id)).all()
    assert [(r.day, r.activity) for r in rows] == [("2026-03-04", "sketch")]  # one row a day


def test_time_is_kept_per_activity_and_per_person(
    sessions: sessionmaker[Session], settings: Settings
) -> None:
    ann, bob = _user(sessions, "ann"), _user(sessions, "bob")
    for i in range(4):  # ann sketches 30 s, then records 20 s
        _beat(sessions, settings, ann, NOON + timedelta(seconds=10 * i))
    for i in range(4, 6):
        _beat(sessions, settings, ann, NOON + timedelta(seconds=10 * i), activity="record")
    _beat(sessions, settings, bob, NOON, activity="record")
    bob_now = _beat(sessions, settings, bob, NOON + timedelta(seconds=5), activity="record")
    ann_now = _summary(sessions, settings, ann, NOON + timedelta(seconds=50))
    assert ann_now.by_activity == {"sketch": 30.0, "record": 20.0}
    assert ann_now.seconds_today == 50.0
    assert bob_now.by_activity == {"sketch": 0.0, "record": 5.0}
    with sessions() as s:
        table = welfare.hours_by_user(s, days=["2026-03-04"])
        assert welfare.hours_by_user(s, days=["2026-03-05"]) == {}
    assert table == {
        ann.id: {"2026-03-04": {"sketch": 30.0, "record": 20.0}},
        bob.id: {"2026-03-04": {"record": 5.0}},
    }


def test_unknown_activities_are_refused(
    sessions: sessionmaker[Session], settings: Settings
) -> None:
    ann = _user(sessions, "ann")
    with pytest.raises(ValueError, match="activity must be one of"):
        _beat(sessions, settings, ann, NOON, activity="browse")
    with sessions() as s:
        assert s.scalars(select(WorkTime)).all() == []


def test_a_pause_of_the_break_gap_is_a_break_and_a_long_stretch_is_reminded(
    sessions: sessionmaker[Session], settings: Settings
) -> None:
    ann = _user(sessions, "ann")
    t = NOON
    state = _beat(sessions, settings, ann, t)
    for _ in range(5):  # 50 s of work: under the 60 s reminder
        t += timedelta(seconds=HEARTBEAT)
        state = _beat(sessions, settings, ann, t)
    assert state.stretch_seconds == 50.0 and not state.break_due
    assert state.break_after_seconds == BREAK_MINUTES * 60
    t += timedelta(seconds=HEARTBEAT)
    state = _beat(sessions, settings, ann, t)
    assert state.stretch_seconds == 60.0 and state.break_due
    assert state.as_dict()["break_due"] is True
    # Still due while the pause is shorter than the gap...
    assert _summary(sessions, settings, ann, t + timedelta(seconds=29)).break_due
    # ...and over once it reaches the gap, without any heartbeat.
    rested = _summary(sessions, settings, ann, t + timedelta(seconds=30))
    assert rested.stretch_seconds == 0.0 and not rested.break_due
    assert rested.seconds_today == 60.0  # the work stays counted
    # Back after the break: a new stretch, and the 30 s pause is not credited as work.
    t += timedelta(seconds=30)
    back = _beat(sessions, settings, ann, t)
    assert back.seconds_today == 60.0 and back.stretch_seconds == 0.0 and not back.break_due
    with sessions() as s:
        assert s.get(ContractorWelfare, ann.id).stretch_started_at == t
    assert _beat(sessions, settings, ann, t + timedelta(seconds=10)).stretch_seconds == 10.0


def test_days_are_utc_days(sessions: sessionmaker[Session], settings: Settings) -> None:
    new_york = timezone(timedelta(hours=-5))
    assert welfare.day_of(datetime(2026, 3, 4, 20, 30, tzinfo=new_york)) == "2026-03-05"
    assert welfare.day_of(datetime(2026, 3, 4, 23, 59, 59, tzinfo=UTC)) == "2026-03-04"
    ann = _user(sessions, "ann")
    midnight = datetime(2026, 3, 5, tzinfo=UTC)
    _beat(sessions, settings, ann, midnight - timedelta(seconds=15))
    _beat(sessions, settings, ann, midnight - timedelta(seconds=5))
    after = _beat(sessions, settings, ann, midnight + timedelta(seconds=5))
    # The heartbeat after midnight credits its 10 s to the new day; the stretch goes on.
    assert after.day == "2026-03-05" and after.seconds_today == 10.0
    assert after.stretch_seconds == 20.0
    before = _summary(sessions, settings, ann, midnight - timedelta(seconds=1))
    assert before.day == "2026-03-04" and before.seconds_today == 10.0


def test_the_cap_is_the_setting_unless_the_person_has_their_own(
    sessions: sessionmaker[Session], settings: Settings
) -> None:
    ann, otto = _user(sessions, "ann"), _user(sessions, "otto", Role.operator)
    assert welfare.cap_hours(settings, None) == CAP_HOURS
    assert (
        welfare.cap_hours(settings.model_copy(update={"welfare_daily_hours_cap": 0}), None) is None
    )
    with transaction(sessions) as s:
        row = welfare.set_cap(s, user_id=ann.id, daily_hours=0.5, set_by=otto.id)
        assert welfare.cap_hours(settings, row) == 0.5
        # An own cap holds even where the setting means "no cap".
        unlimited = settings.model_copy(update={"welfare_daily_hours_cap": 0})
        assert welfare.cap_hours(unlimited, row) == 0.5
    state = _summary(sessions, settings, ann, NOON)
    assert state.cap_hours == 0.5 and state.as_dict()["remaining_seconds"] == 1800.0
    with transaction(sessions) as s:
        cleared = welfare.set_cap(s, user_id=ann.id, daily_hours=None, set_by=otto.id)
        assert cleared.daily_hours_cap is None and cleared.cap_set_by == otto.id
    assert _summary(sessions, settings, ann, NOON).cap_hours == CAP_HOURS
    with sessions() as s:
        entries = s.scalars(
            select(AuditEntry).where(AuditEntry.action == "welfare.cap").order_by(AuditEntry.id)
        ).all()
    assert [(e.user_id, e.target, e.details) for e in entries] == [
        (otto.id, f"user:{ann.id}", {"daily_hours_cap": 0.5}),
        (otto.id, f"user:{ann.id}", {"daily_hours_cap": None}),
    ]


def _today(total: float) -> datetime:
    """A start by the clock (check_daily_cap reads it) from which ``total`` seconds of
    heartbeats stay within today's UTC day."""
    now = datetime.now(UTC)
    return max(now - timedelta(seconds=total), now.replace(hour=0, minute=0, second=0))


def test_over_the_daily_cap_new_work_is_refused_to_contractors_only(
    sessions: sessionmaker[Session], settings: Settings
) -> None:
    ann, rita = _user(sessions, "ann"), _user(sessions, "rita", Role.researcher)
    with transaction(sessions) as s:
        welfare.set_cap(s, user_id=ann.id, daily_hours=0.01, set_by=None)  # 36 s
        welfare.set_cap(s, user_id=rita.id, daily_hours=0.01, set_by=None)
    start = _today(50)
    for i in range(4):  # 30 s
        _beat(sessions, settings, ann, start + timedelta(seconds=HEARTBEAT * i))
    with sessions() as s:
        welfare.check_daily_cap(s, settings, user_id=ann.id)  # 30 s < 36 s: allowed
        assert not welfare.summary(s, settings, user_id=ann.id).over_cap
    assert welfare.cap_refusal(sessions, settings, ann) is None
    for i in range(4, 6):  # 50 s
        _beat(sessions, settings, ann, start + timedelta(seconds=HEARTBEAT * i))
    with sessions() as s:
        state = welfare.summary(s, settings, user_id=ann.id)
        assert state.seconds_today == 50.0
        assert state.over_cap and state.as_dict()["remaining_seconds"] == 0.0
        with pytest.raises(welfare.DailyCapReached) as refused:
            welfare.check_daily_cap(s, settings, user_id=ann.id)
    assert refused.value.status == 403 and refused.value.code == "daily_cap_reached"
    assert refused.value.details == {"seconds_today": 50.0, "cap_hours": 0.01}
    assert isinstance(welfare.cap_refusal(sessions, settings, ann), welfare.DailyCapReached)
    # The cap is for contractors' work: a researcher over the same cap is not refused.
    for i in range(6):
        _beat(sessions, settings, rita, start + timedelta(seconds=HEARTBEAT * i))
    with sessions() as s:
        assert welfare.summary(s, settings, user_id=rita.id).over_cap
    assert welfare.cap_refusal(sessions, settings, rita) is None
    assert welfare.cap_refusal(sessions, settings, None) is None
