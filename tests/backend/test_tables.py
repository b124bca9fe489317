"""Table types: every moment in time is stored as UTC and read back timezone-aware."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta, timezone

from sqlalchemy import select, text
from sqlalchemy.orm import Session, sessionmaker

from backend.tables import Role, User, as_utc

INDIA = timezone(timedelta(hours=5, minutes=30))
NOON_UTC = datetime(2026, 1, 1, 12, 0, tzinfo=UTC)


def test_as_utc_takes_naive_values_as_utc_and_converts_the_others() -> None:
    assert as_utc(None) is None
    assert as_utc(datetime(2026, 1, 1, 12, 0)) == NOON_UTC
    converted = as_utc(datetime(2026, 1, 1, 17, 30, tzinfo=INDIA))
    assert converted == NOON_UTC and converted.tzinfo is UTC


def test_moments_are_stored_as_utc_and_read_back_aware_on_both_databases(
    sessions: sessionmaker[Session],
) -> None:
    written = {
        "aware": NOON_UTC,
        "elsewhere": datetime(2026, 1, 1, 17, 30, tzinfo=INDIA),  # noon UTC too
        "naive": datetime(2026, 1, 1, 12, 0),  # taken to be UTC
        "later": NOON_UTC + timedelta(hours=1),
    }
    with sessions() as s, s.begin():
        s.add_all(
            User(username=name, role=Role.contractor, created_at=at) for name, at in written.items()
        )
    with sessions() as s:
        postgres = s.get_bind().dialect.name == "postgresql"
        if postgres:  # it answers in the session's time zone: not UTC here
            s.execute(text("SET TIME ZONE 'Asia/Kolkata'"))
        read = {u.username: u.created_at for u in s.scalars(select(User))}
        assert all(at.tzinfo is UTC for at in read.values()), read
        assert read == {name: as_utc(at) for name, at in written.items()}
        # Comparisons in SQL bind through the same type, whatever zone the value is in.
        since = datetime(2026, 1, 1, 18, 0, tzinfo=INDIA)  # 12:30 UTC
        assert s.scalars(select(User.username).where(User.created_at > since)).all() == ["later"]
        # Core queries read through it too.
        newest = s.scalar(select(User.created_at).order_by(User.created_at.desc()).limit(1))
        assert newest == NOON_UTC + timedelta(hours=1) and newest.tzinfo is UTC
        if not postgres:  # SQLite keeps text without an offset: it must be UTC
            stored = s.scalar(text("SELECT created_at FROM users WHERE username = 'elsewhere'"))
            assert stored.startswith("2026-01-01 12:00:00")
