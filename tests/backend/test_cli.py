"""The `request3d` command line: help everywhere, a real server, accounts."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from support.server import start_server, stop_server

COMMANDS = [
    [],
    ["serve"],
    ["worker"],
    ["db"],
    ["db", "upgrade"],
    ["db", "check"],
    ["users"],
    ["users", "create"],
    ["tokens"],
    ["tokens", "create"],
    ["models"],
    ["pipeline"],
    ["pipeline", "run"],
]


def request3d(*args: str, env: dict[str, str] | None = None, input: str | None = None):
    exe = Path(sys.executable).with_name("request3d")
    return subprocess.run(
        [str(exe), *args],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        input=input,
        timeout=120,
    )


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "request3d")
def test_help(command: list[str]) -> None:
    result = request3d(*command, "--help")
    assert result.returncode == 0, result.stderr
    assert "Usage:" in result.stdout


def test_version_matches_the_installed_package() -> None:
    from importlib.metadata import version

    result = request3d("--version")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"request3d {version('request3d')}"


def test_serve_answers_healthz_and_creates_one_admin(tmp_path: Path) -> None:
    server = start_server(tmp_path / "data")
    try:
        body = httpx.get(f"{server.url}/healthz").json()
        assert body["status"] == "ok" and body["database"] == "sqlite"
        assert httpx.get(f"{server.url}/docs").status_code == 200
        assert httpx.get(f"{server.url}/openapi.json").json()["info"]["title"] == "request3d"
        # A browser that is not signed in is sent to the login page.
        landing = httpx.get(server.url + "/", headers={"Accept": "text/html"})
        assert landing.status_code == 303 and landing.headers["location"].startswith("/login")
        login = httpx.get(server.url + "/login", headers={"Accept": "text/html"})
        assert login.status_code == 200 and 'data-page="login"' in login.text
    finally:
        stop_server(server)
    log = server.log()
    assert log.count("created admin account") == 1, log
    assert (tmp_path / "data" / "request3d.db").exists()
    # A second start on the same data folder keeps the admin and prints no new password.
    again = start_server(tmp_path / "data")
    stop_server(again)
    assert "created admin account" not in again.log()


def test_db_upgrade_and_users_create(tmp_path: Path) -> None:
    env = {"REQUEST3D_DATA_DIR": str(tmp_path)}
    assert request3d("db", "upgrade", env=env).returncode == 0
    assert request3d("db", "check", env=env).returncode == 0

    made = request3d("users", "create", "--username", "ann", "--role", "contractor", env=env)
    assert made.returncode == 0, made.stderr
    assert "password (shown once):" in made.stdout

    piped = request3d(
        "users",
        "create",
        "--username",
        "bob",
        "--role",
        "researcher",
        "--password-stdin",
        env=env,
        input="correct horse battery\n",
    )
    assert piped.returncode == 0 and "shown once" not in piped.stdout

    duplicate = request3d("users", "create", "--username", "ann", "--role", "admin", env=env)
    assert duplicate.returncode == 1 and "already exists" in duplicate.stderr
    bad_role = request3d("users", "create", "--username", "cy", "--role", "boss", env=env)
    assert bad_role.returncode == 1 and "contractor, operator, researcher, admin" in bad_role.stderr

    token = request3d("tokens", "create", "--username", "bob", "--scope", "read", env=env)
    assert token.returncode == 0, token.stderr
    assert token.stdout.strip().split()[-1].startswith("r3d_")
    unknown = request3d("tokens", "create", "--username", "bob", "--scope", "root", env=env)
    assert unknown.returncode == 1 and "unknown scope" in unknown.stderr


def test_serve_refuses_a_bad_allocator_before_writing_anything(tmp_path: Path) -> None:
    # The embedded worker's jobs would fail to start: say so at once, not in the worker's log.
    env = {"REQUEST3D_DATA_DIR": str(tmp_path / "data"), "REQUEST3D_ALLOCATOR": "tcmalloc"}
    proc = request3d("serve", "--port", "1", env=env)
    assert proc.returncode == 1
    assert "error: REQUEST3D_ALLOCATOR='tcmalloc' is not one of" in proc.stderr
    assert not (tmp_path / "data").exists()  # no database, no admin created
