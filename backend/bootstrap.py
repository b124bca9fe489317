"""First-run setup: an empty database gets an admin account, announced once with a link."""

from __future__ import annotations

import typer
from sqlalchemy import func, select

from backend.accounts import create_user, generate_password
from backend.core.config import Settings
from backend.core.db import make_engine, make_sessionmaker, transaction
from backend.core.security import create_login_link
from backend.tables import Role, User

ADMIN_USERNAME = "admin"


def first_run(settings: Settings) -> str | None:
    """Create the first admin on an empty database and print its one-time login link.

    The admin gets no usable password: the link signs them in once, then they set one
    (``POST /api/v1/me/password`` needs no current password while the account has none).
    Returns the link, or None when the database had users already.
    """
    engine = make_engine(settings.resolved_database_url)
    try:
        with transaction(make_sessionmaker(engine)) as session:
            if session.scalar(select(func.count()).select_from(User)):
                return None
            user = create_user(
                session, username=ADMIN_USERNAME, role=Role.admin, password=generate_password()
            )
            user.password_hash = None
            token = create_login_link(session, user=user, hours=settings.login_link_hours)
    finally:
        engine.dispose()
    link = f"{settings.resolved_public_url}/login?once={token}"
    typer.secho(
        f"First run: created admin account {ADMIN_USERNAME!r}. Sign in with this one-time link "
        f"(works once, for {settings.login_link_hours:g} hours), then set a password:\n  {link}",
        fg=typer.colors.YELLOW,
    )
    return link
