"""The ``request3d`` command line."""

from __future__ import annotations

import functools
import logging
import os
import signal
import subprocess
import sys
from typing import Annotated

import typer

from backend.core.config import get_settings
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


def _fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=1)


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
    settings = get_settings()
    logging.basicConfig(level=settings.log_level.upper(), format="%(levelname)s %(message)s")
    run_worker = settings.run_embedded_worker if worker is None else worker
    if run_worker:
        try:
            allocator_env()  # the worker's jobs start under it: a bad value stops us here
        except AllocatorError as exc:
            _fail(str(exc))

    if settings.is_embedded:
        from backend.migrate import upgrade

        settings.data_dir.mkdir(parents=True, exist_ok=True)
        upgrade(settings.resolved_database_url)

    from backend.bootstrap import first_run

    first_run(settings)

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

    settings = get_settings()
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
    from backend.migrate import upgrade

    settings = get_settings()
    upgrade(settings.resolved_database_url, revision)
    typer.echo(f"database at {revision}: {settings.resolved_database_url.split('@')[-1]}")


@db_app.command("check")
def db_check() -> None:
    """Fail if the tables in code drifted from the migrations."""
    from alembic.util.exc import AutogenerateDiffsDetected

    from backend.migrate import check

    try:
        check(get_settings().resolved_database_url)
    except AutogenerateDiffsDetected as exc:
        _fail(str(exc))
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
    from backend.core.db import make_engine, make_sessionmaker, transaction
    from backend.tables import Role

    try:
        role_value = Role(role)
    except ValueError:
        _fail(f"unknown role {role!r}; choose one of: {', '.join(r.value for r in Role)}")
    generated = not password_stdin
    password = generate_password() if generated else sys.stdin.readline().rstrip("\n")
    settings = get_settings()
    engine = make_engine(settings.resolved_database_url)
    try:
        with transaction(make_sessionmaker(engine)) as session:
            create_user(session, username=username, role=role_value, password=password)
    except AccountError as exc:
        _fail(str(exc))
    finally:
        engine.dispose()
    typer.echo(f"created {role_value.value} {username!r}")
    if generated:
        typer.echo(f"password (shown once): {password}")


@tokens_app.command("create")
def tokens_create(
    username: Annotated[str, typer.Option(help="Owner of the token.")],
    scope: Annotated[
        list[str] | None, typer.Option(help="Scope to grant (repeat the option).")
    ] = None,
) -> None:
    """Create an API token for a user and print it once."""
    from backend.accounts import tokens_cli_create

    tokens_cli_create(get_settings(), username=username, scopes=scope or [])


def main() -> None:
    """Entry point of the ``request3d`` command and of ``python -m backend.cli``.

    ``request3d models`` commands that compute with the models first re-execute under the
    memory allocator of :mod:`models.allocator`, as ``python -m models`` does.
    """
    if sys.argv[1:2] == ["models"]:
        allocator_for(sys.argv[2:])
    app()


if __name__ == "__main__":
    main()
