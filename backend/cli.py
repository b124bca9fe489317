"""The ``request3d`` command line."""

from __future__ import annotations

import contextlib
import errno
import functools
import logging
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from typing import TYPE_CHECKING, Annotated

import typer

from backend.core.config import (
    Settings,
    database_url_problem,
    get_settings,
    redact_url,
    settings_error_message,
)
from backend.jobs.run import die_with_parent
from backend.pipeline.cli import app as pipeline_app
from models.allocator import AllocatorError, allocator_env
from models.cli import allocator_for
from models.cli import app as models_app

app = typer.Typer(
    help="request3d: ReQueST in 3D, safe RL from demonstrations and reward sketches.",
    no_args_is_help=True,
    add_completion=False,
)
db_app = typer.Typer(help="Database schema migrations.", no_args_is_help=True)
users_app = typer.Typer(help="Manage user accounts.", no_args_is_help=True)
tokens_app = typer.Typer(help="Manage API tokens.", no_args_is_help=True)
app.add_typer(db_app, name="db")
app.add_typer(users_app, name="users")
app.add_typer(tokens_app, name="tokens")
app.add_typer(models_app, name="models")
app.add_typer(pipeline_app, name="pipeline")

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

    from backend.tables import User


def _print_version(value: bool) -> None:
    if value:
        from backend import __version__

        typer.echo(f"request3d {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            callback=_print_version,
            is_eager=True,
            help="Print the installed version and exit.",
        ),
    ] = False,
) -> None:
    """request3d: ReQueST in 3D, safe RL from demonstrations and reward sketches."""


def _fail(message: str, code: int = 1) -> None:
    """Print ``error: message`` (one line, no traceback) and exit with ``code``."""
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=code)


def _settings() -> Settings:
    """The settings from the environment; a bad ``REQUEST3D_*`` value (or a database URL
    SQLAlchemy cannot open) is an ``error:`` line and exit code 2."""
    from pydantic import ValidationError

    try:
        settings = get_settings()
    except ValidationError as exc:
        _fail(settings_error_message(exc), code=2)
    problem = database_url_problem(settings.resolved_database_url)
    if problem:
        _fail(problem, code=2)
    return settings


@contextlib.contextmanager
def _database(settings: Settings) -> Iterator[Session]:
    """A session in one transaction (committed on exit); a database that cannot be opened
    or is not migrated is an ``error:`` line and exit code 1, and is left as it was."""
    from sqlalchemy.exc import OperationalError, ProgrammingError

    from backend.core.db import make_engine, make_sessionmaker, transaction
    from backend.migrate import DatabaseNotReady, require_migrated

    url = settings.resolved_database_url
    try:
        require_migrated(url, at_head=False)
    except DatabaseNotReady as exc:
        _fail(str(exc))
    except OperationalError as exc:
        _fail(f"database {redact_url(url)}: {str(exc.orig or exc).strip().splitlines()[0]}")
    engine = make_engine(url)
    try:
        with transaction(make_sessionmaker(engine)) as session:
            yield session
    except (OperationalError, ProgrammingError) as exc:
        first = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
        hint = " (run `request3d db upgrade`?)" if "no such table" in first else ""
        _fail(f"database {redact_url(url)}: {first}{hint}")
    finally:
        engine.dispose()


def _user(session: Session, username: str) -> User:
    from sqlalchemy import select

    from backend.tables import User

    user = session.scalar(select(User).where(User.username == username))
    if user is None:
        _fail(f"no user {username!r}")
    return user


def _check_port_free(host: str, port: int) -> None:
    """Fail unless ``host:port`` can be bound, as uvicorn will bind it (SO_REUSEADDR)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:  # socket.gaierror too: a host name that does not resolve
            if exc.errno == errno.EADDRINUSE:
                _fail(f"port {port} on {host} is in use (choose another with --port)")
            _fail(f"cannot listen on {host} port {port}: {exc.strerror or exc}")
        except UnicodeError as exc:  # a host name that cannot be encoded (IDNA)
            _fail(f"cannot listen on {host!r} port {port}: {exc}")


def _check_store_or_fail(settings: Settings) -> None:
    """Refuse to start on a database that belongs to another artifact store."""
    from backend.artifacts import ArtifactStore
    from backend.core.db import make_engine, make_sessionmaker
    from backend.deployment import StoreMismatch, check_store

    engine = make_engine(settings.resolved_database_url)
    try:
        check_store(make_sessionmaker(engine), ArtifactStore.from_settings(settings))
    except StoreMismatch as exc:
        _fail(str(exc))
    finally:
        engine.dispose()


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="Interface to listen on.")] = None,
    port: Annotated[int | None, typer.Option(help="TCP port to listen on.")] = None,
    worker: Annotated[
        bool | None,
        typer.Option("--worker/--no-worker", help="Start one job worker beside the server."),
    ] = None,
) -> None:
    """Run the web service (and, in embedded mode, migrations and one worker)."""
    import uvicorn

    overrides: dict[str, object] = {}
    if host is not None:
        overrides["REQUEST3D_HOST"] = host
    if port is not None:
        overrides["REQUEST3D_PORT"] = str(port)
    os.environ.update({k: str(v) for k, v in overrides.items()})
    settings = _settings()
    logging.basicConfig(level=settings.log_level.upper(), format="%(levelname)s %(message)s")
    run_worker = settings.run_embedded_worker if worker is None else worker
    if run_worker:
        try:
            allocator_env()  # the worker's jobs start under it: a bad value stops us here
        except AllocatorError as exc:
            _fail(str(exc))
    # Before migrating and announcing the URL: uvicorn would only find out after both.
    _check_port_free(settings.host, settings.port)

    if settings.is_embedded:
        from backend.migrate import upgrade

        settings.data_dir.mkdir(parents=True, exist_ok=True)
        upgrade(settings.resolved_database_url)

    from backend.bootstrap import first_run

    first_run(settings)
    _check_store_or_fail(settings)

    worker_process: subprocess.Popen[bytes] | None = None
    if run_worker:
        worker_process = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "worker"],
            # The embedded worker must not outlive a server killed with SIGKILL.
            preexec_fn=functools.partial(die_with_parent, signal.SIGTERM),
        )

    typer.secho(f"request3d is serving at {settings.resolved_public_url}", fg=typer.colors.GREEN)
    try:
        uvicorn.run(
            "backend.main:create_served_app",
            factory=True,
            host=settings.host,
            port=settings.port,
            log_level=settings.log_level.lower(),
            ws_max_size=64 * 1024,
            # Teleop frames are JPEGs: deflating them again costs CPU per frame on both ends
            # and saves nothing.
            ws_per_message_deflate=False,
        )
    finally:
        if worker_process is not None:
            worker_process.send_signal(signal.SIGTERM)
            try:
                worker_process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                worker_process.kill()


@app.command("worker")
def worker_command(
    once: Annotated[bool, typer.Option(help="Run at most one job, then exit.")] = False,
    kind: Annotated[
        list[str] | None,
        typer.Option(help="Only claim jobs of this kind (repeat the option). Default: all."),
    ] = None,
) -> None:
    """Claim and run jobs from the queue until stopped."""
    from backend.worker import CodeChanged, run_worker

    settings = _settings()
    logging.basicConfig(level=settings.log_level.upper(), format="%(levelname)s %(message)s")
    try:
        run_worker(settings, once=once, kinds=kind or None)
    except ValueError as exc:
        _fail(str(exc))
    except CodeChanged as exc:
        # The same process (PID, arguments, environment) with the code now on disk.
        logging.getLogger("request3d.worker").warning("%s", exc)
        sys.stdout.flush()
        sys.stderr.flush()
        os.execv(sys.executable, list(sys.orig_argv))


@db_app.command("upgrade")
def db_upgrade(
    revision: Annotated[str, typer.Argument(help="Target revision.")] = "head",
) -> None:
    """Apply the database migrations up to REVISION (default: the newest)."""
    from alembic.util.exc import CommandError
    from sqlalchemy.exc import OperationalError

    from backend.migrate import upgrade

    settings = _settings()
    url = settings.resolved_database_url
    try:
        upgrade(url, revision)
    except CommandError as exc:
        _fail(f"cannot upgrade to {revision!r}: {exc}")
    except OperationalError as exc:
        _fail(f"database {redact_url(url)}: {str(exc.orig or exc).strip().splitlines()[0]}")
    typer.echo(f"database at {revision}: {url.split('@')[-1]}")


@db_app.command("check")
def db_check() -> None:
    """Fail if the database is missing or not migrated, or its tables drifted from the
    migrations (creates nothing)."""
    from alembic.util.exc import CommandError
    from sqlalchemy.exc import OperationalError

    from backend.migrate import DatabaseNotReady, check

    url = _settings().resolved_database_url
    try:
        check(url)
    except (DatabaseNotReady, CommandError) as exc:  # AutogenerateDiffsDetected included
        _fail(str(exc))
    except OperationalError as exc:
        _fail(f"database {redact_url(url)}: {str(exc.orig or exc).strip().splitlines()[0]}")
    typer.echo("no drift: the migrations match the tables")


@users_app.command("create")
def users_create(
    username: Annotated[str, typer.Option(help="Login name (letters, digits, . _ -).")],
    role: Annotated[str, typer.Option(help="contractor, operator, researcher or admin.")],
    password_stdin: Annotated[
        bool, typer.Option("--password-stdin", help="Read the password from stdin.")
    ] = False,
) -> None:
    """Create a user; the password is read from stdin or generated and printed once."""
    from backend.accounts import AccountError, create_user, generate_password
    from backend.tables import Role

    try:
        role_value = Role(role)
    except ValueError:
        _fail(f"unknown role {role!r}; choose one of: {', '.join(r.value for r in Role)}")
    generated = not password_stdin
    password = generate_password() if generated else sys.stdin.readline().rstrip("\n")
    settings = _settings()
    try:
        with _database(settings) as session:
            create_user(session, username=username, role=role_value, password=password)
    except AccountError as exc:
        _fail(str(exc))
    typer.echo(f"created {role_value.value} {username!r}")
    if generated:
        typer.echo(f"password (shown once): {password}")


@tokens_app.command("create")
def tokens_create(
    username: Annotated[str, typer.Option(help="Owner of the token.")],
    scope: Annotated[
        list[str] | None,
        typer.Option(help="Scope to grant (repeat the option; default: read)."),
    ] = None,
    name: Annotated[str, typer.Option(help="A name to recognise the token by.")] = "",
    days: Annotated[
        int, typer.Option(min=1, max=365, help="Days until the token expires (1-365).")
    ] = 90,
) -> None:
    """Create an API token for a user and print it once.

    The scopes are those the user's role may grant, as for ``POST /api/v1/tokens``.
    """
    from backend.accounts import AccountError, ScopeNotAllowed, check_grantable, create_token

    scopes = scope or ["read"]
    if len(name) > 128:
        _fail(f"--name is {len(name)} characters long; at most 128")
    settings = _settings()
    with _database(settings) as session:
        user = _user(session, username)
        try:
            check_grantable(user.role, scopes)  # the API's rule
        except ScopeNotAllowed as exc:
            _fail(f"the role of {username!r} ({exc.role.value}) {exc}")
        try:
            row, plain = create_token(session, user=user, scopes=scopes, name=name, days=days)
        except AccountError as exc:
            _fail(str(exc))
    typer.echo(f"token {row.id} for {username!r} (shown once): {plain}")


def _when(value: object) -> str:
    if value is None:
        return "-"
    return value.strftime("%Y-%m-%d %H:%M")  # type: ignore[attr-defined]


@tokens_app.command("list")
def tokens_list(
    username: Annotated[str, typer.Option(help="Owner of the tokens.")],
) -> None:
    """List a user's API tokens (never their secrets), revoked and expired ones included."""
    from sqlalchemy import select

    from backend.tables import ApiToken

    with _database(_settings()) as session:
        user = _user(session, username)
        rows = session.scalars(
            select(ApiToken).where(ApiToken.user_id == user.id).order_by(ApiToken.id)
        ).all()
    if not rows:
        typer.echo(f"no tokens for {username!r}")
        return
    header = ("id", "prefix", "name", "scopes", "created", "expires", "revoked", "last used")
    table = [header] + [
        (
            str(r.id),
            r.prefix,
            r.name or "-",
            ",".join(r.scopes),
            _when(r.created_at),
            _when(r.expires_at),
            _when(r.revoked_at),
            _when(r.last_used_at),
        )
        for r in rows
    ]
    widths = [max(len(line[i]) for line in table) for i in range(len(header))]
    for line in table:
        typer.echo("  ".join(cell.ljust(w) for cell, w in zip(line, widths, strict=True)).rstrip())


@tokens_app.command("revoke")
def tokens_revoke(
    token_id: Annotated[int, typer.Argument(help="Id of the token (`request3d tokens list`).")],
) -> None:
    """Revoke an API token; running servers refuse it within ``auth_cache_seconds``."""
    from datetime import UTC, datetime

    from backend.store.audit import audit
    from backend.tables import ApiToken

    with _database(_settings()) as session:
        row = session.get(ApiToken, token_id)
        if row is None:
            _fail(f"no token {token_id}")
        if row.revoked_at is not None:
            typer.echo(f"token {token_id} ({row.prefix}) was already revoked")
            return
        row.revoked_at = datetime.now(UTC)
        # The audit entry the API writes (DELETE /api/v1/tokens/{id}); no user did it here.
        audit(
            session,
            actor_id=None,
            action="token.revoke",
            target=f"token:{row.id}",
            details={"prefix": row.prefix, "owner_id": row.user_id, "via": "cli"},
        )
    typer.echo(f"revoked token {token_id} ({row.prefix})")


def main() -> None:
    """Entry point of the ``request3d`` command and of ``python -m backend.cli``.

    ``request3d models`` commands that compute with the models first re-execute under the
    memory allocator of :mod:`models.allocator`, as ``python -m models`` does.
    """
    from alembic.util.exc import CommandError
    from pydantic import ValidationError

    if sys.argv[1:2] == ["models"]:
        allocator_for(sys.argv[2:])
    # The commands turn the errors they expect into `error:` lines; these two can also come
    # from deeper down (the settings read again, a migration run on the way).
    try:
        app()
    except ValidationError as exc:
        if exc.title != "Settings":
            raise
        typer.secho(f"error: {settings_error_message(exc)}", fg=typer.colors.RED, err=True)
        raise SystemExit(2) from None
    except CommandError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
