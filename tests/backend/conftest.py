"""Fixtures for the backend tests: an app on a real database (``support.api``), or only its
sessions."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy.orm import Session, sessionmaker
from support.api import Api, build_api

from backend.core.db import make_engine, make_sessionmaker
from backend.migrate import upgrade


@pytest.fixture
def api(tmp_path: Path, database_url: str) -> Iterator[Api]:
    """An app on a fresh real database (each test runs on SQLite and on PostgreSQL)."""
    built = build_api(tmp_path, database_url)
    yield built
    built.app.state.engine.dispose()


@pytest.fixture
def sqlite_api(tmp_path: Path, sqlite_url: str) -> Iterator[Api]:
    """An app on SQLite only (for tests about things the database does not change)."""
    built = build_api(tmp_path, sqlite_url)
    yield built
    built.app.state.engine.dispose()


@pytest.fixture
def sessions(database_url: str) -> Iterator[sessionmaker[Session]]:
    """Sessions on a fresh real database migrated to the newest revision, without an app."""
    upgrade(database_url)
    engine = make_engine(database_url)
    try:
        yield make_sessionmaker(engine)
    finally:
        engine.dispose()


@pytest.fixture(autouse=True)
def _cheap_password_hashing(monkeypatch: pytest.MonkeyPatch) -> None:
    # Argon2 at production cost takes ~0.1 s per hash on this CPU; tests sign in hundreds of
    # times. The parameters live in the hash, so verification follows them.
    from argon2 import PasswordHasher

    import backend.accounts

    monkeypatch.setattr(
        backend.accounts, "_hasher", PasswordHasher(time_cost=1, memory_cost=1024, parallelism=1)
    )
