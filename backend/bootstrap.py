"""First-run setup: an empty database gets an admin account, announced once."""

from __future__ import annotations

import typer
from sqlalchemy import func, select

from backend.accounts import create_user, generate_password
from backend.core.config import Settings
from backend.core.db import make_engine, make_sessionmaker, transaction
from backend.tables import Role, User

ADMIN_USERNAME = "admin"


def first_run(settings: Settings) -> str | None:
    """Create the first admin on an empty database and print its one-time login."""
    engine = make_engine(settings.resolved_database_url)
    try:
        with transaction(make_sessionmaker(engine)) as session:
            if session.scalar(select(func.count()).select_from(User)):
                return None
            password = generate_password()
            create_user(session, username=ADMIN_USERNAME, role=Role.admin, password=password)
    finally:
        engine.dispose()
    typer.secho(
        f"First run: created admin account. Sign in at {settings.resolved_public_url}/login "
        f"with username {ADMIN_USERNAME!r} and password {password!r} (shown only this once).",
        fg=typer.colors.YELLOW,
    )
    return password
