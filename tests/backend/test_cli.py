"""The `request3d` command line: help everywhere, a real server, accounts."""

from __future__ import annotations

import os
import subprocess
import sys
import time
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
    ["tokens", "list"],
    ["tokens", "revoke"],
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
    # One validation for the CLI and the API: a trailing newline is not part of a name.
    newline = request3d("users", "create", "--username", "nl\n", "--role", "admin", env=env)
    assert newline.returncode == 1 and "invalid username" in newline.stderr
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


# -- errors are one `error:` line and a non-zero exit, never a traceback ---------------------


def assert_clean_error(result, code: int, *needles: str) -> str:
    """The command failed with ``code`` and one readable line naming every needle."""
    assert result.returncode == code, (result.returncode, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr + result.stdout
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize(
    ("setting", "needles"),
    [
        ("sketch_noise=lots", ["sketch_noise must be a number (float), got 'lots'"]),
        ("demonstrations=2.5", ["demonstrations must be an integer (int), got '2.5'"]),
        ("demonstrations=abc", ["demonstrations must be an integer (int), got 'abc'"]),
        ("nosuchkey=3", ["unknown setting 'nosuchkey'", "known settings: variant, preset,"]),
        ("eval_max_steps=many", ["eval_max_steps must be an integer or null (int | None)"]),
        ("test_fraction=1.5", ["test_fraction must be in (0, 1), got 1.5"]),
        ('job_overrides={"train_dynamics": {"total_stepz": 5}}', ["train_dynamics.total_stepz"]),
    ],
)
def test_pipeline_set_is_checked_before_any_service(
    tmp_path: Path, setting: str, needles: list[str]
) -> None:
    # Nothing listens on port 9: an error about the connection would mean the run had started.
    work = tmp_path / "work"
    result = request3d(
        "pipeline", "run", "--service", "http://127.0.0.1:9", "--token", "t",
        "--work-dir", str(work), "--set", "demonstrations=4", "--set", setting,
    )  # fmt: skip
    line = assert_clean_error(result, 2, *needles)
    assert "127.0.0.1:9" not in line and "service" not in line
    assert not work.exists()


def test_pipeline_set_parses_each_setting_as_its_type(tmp_path: Path) -> None:
    # Valid settings get as far as the service (and no further: nothing listens on port 9).
    result = request3d(
        "pipeline", "run", "--service", "http://127.0.0.1:9", "--token", "t",
        "--work-dir", str(tmp_path / "work"), "--set", "demonstrations=4",
        "--set", "sketch_noise=0.1", "--set", "baselines=random,sparse",
        "--set", "eval_max_steps=null",
    )  # fmt: skip
    assert_clean_error(result, 1, "no answer from the service")


def test_models_params_names_an_unknown_preset() -> None:
    result = request3d("models", "params", "--preset", "huge")
    assert_clean_error(result, 2, "unknown preset 'huge'; choose one of ['paper', 'small', 'tiny']")


def test_db_commands_fail_readably_and_check_creates_nothing(tmp_path: Path) -> None:
    env = {"REQUEST3D_DATA_DIR": str(tmp_path / "data")}
    assert_clean_error(
        request3d("db", "upgrade", "nosuchrev", env=env), 1, "Can't locate revision", "nosuchrev"
    )
    missing = tmp_path / "nonexistent" / "dir"
    env_missing = {"REQUEST3D_DATABASE_URL": f"sqlite:///{missing / 'x.db'}"}
    assert_clean_error(
        request3d("db", "check", env=env_missing), 1, f"no database at {missing / 'x.db'}"
    )
    assert not (tmp_path / "nonexistent").exists()
    # An empty database file is there but not migrated: say so, and leave it empty.
    empty = tmp_path / "empty.db"
    empty.touch()
    env_empty = {"REQUEST3D_DATABASE_URL": f"sqlite:///{empty}"}
    assert_clean_error(request3d("db", "check", env=env_empty), 1, "is not migrated")
    assert_clean_error(
        request3d("users", "create", "--username", "ann", "--role", "admin", env=env_empty),
        1,
        "is not migrated",
        "request3d db upgrade",
    )
    assert empty.stat().st_size == 0


def test_a_database_url_that_is_not_one_is_named(tmp_path: Path) -> None:
    env = {"REQUEST3D_DATA_DIR": str(tmp_path), "REQUEST3D_DATABASE_URL": "notaurl"}
    result = request3d("users", "create", "--username", "z", "--role", "admin", env=env)
    line = assert_clean_error(
        result, 2, "REQUEST3D_DATABASE_URL='notaurl' is not a valid SQLAlchemy URL"
    )
    assert "SECRET_KEY" not in line
    bad_port = request3d("db", "check", env={"REQUEST3D_PORT": "99999"})
    assert_clean_error(bad_port, 2, "REQUEST3D_PORT", "65535")


def test_serve_refuses_a_port_in_use_before_migrating(tmp_path: Path) -> None:
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        env = {"REQUEST3D_DATA_DIR": str(tmp_path / "data")}
        result = request3d("serve", "--port", str(port), "--no-worker", env=env)
    assert_clean_error(result, 1, f"port {port} on 127.0.0.1 is in use")
    assert "serving at" not in result.stdout
    assert not (tmp_path / "data").exists()  # no migrations, no admin


def test_tokens_follow_the_api_rules_and_can_be_listed_and_revoked(tmp_path: Path) -> None:
    from sqlalchemy import create_engine, text

    server = start_server(tmp_path / "data")  # migrates the database
    env = {"REQUEST3D_DATA_DIR": str(tmp_path / "data")}
    try:
        for name, role in (("carl", "contractor"), ("rita", "researcher")):
            made = request3d("users", "create", "--username", name, "--role", role, env=env)
            assert made.returncode == 0, made.stderr
        # The API's rule: a role grants only the scopes it may (403 from POST /api/v1/tokens).
        refused = request3d(
            "tokens", "create", "--username", "carl", "--scope", "teleop:lockstep", env=env
        )
        assert_clean_error(
            refused, 1, "the role of 'carl' (contractor) may not grant scope(s) ['teleop:lockstep']"
        )
        assert (
            "no tokens for 'carl'"
            in request3d("tokens", "list", "--username", "carl", env=env).stdout
        )

        made = request3d(
            "tokens", "create", "--username", "rita", "--scope", "read",
            "--name", "laptop", "--days", "7", env=env,
        )  # fmt: skip
        assert made.returncode == 0, made.stderr
        secret = made.stdout.split()[-1]
        token_id = made.stdout.split()[1]
        auth = {"Authorization": f"Bearer {secret}"}
        assert httpx.get(f"{server.url}/api/v1/me", headers=auth).status_code == 200

        listed = request3d("tokens", "list", "--username", "rita", env=env)
        assert listed.returncode == 0, listed.stderr
        row = next(line for line in listed.stdout.splitlines() if line.startswith(token_id + " "))
        assert "laptop" in row and "read" in row and secret.split("_")[1] in row
        assert secret not in listed.stdout

        revoked = request3d("tokens", "revoke", token_id, env=env)
        assert revoked.returncode == 0 and f"revoked token {token_id}" in revoked.stdout
        # Another process revoked it: the server sees it within auth_cache_seconds (1 s).
        deadline = time.monotonic() + 10
        while httpx.get(f"{server.url}/api/v1/me", headers=auth).status_code != 401:
            assert time.monotonic() < deadline, "the revoked token still works"
            time.sleep(0.2)
        again = request3d("tokens", "revoke", token_id, env=env)
        assert again.returncode == 0 and "already revoked" in again.stdout
        assert_clean_error(request3d("tokens", "revoke", "9999", env=env), 1, "no token 9999")
    finally:
        stop_server(server)
    engine = create_engine(f"sqlite:///{tmp_path / 'data' / 'request3d.db'}")
    with engine.connect() as conn:
        audits = conn.execute(
            text("SELECT target FROM audit_log WHERE action = 'token.revoke'")
        ).all()
    engine.dispose()
    assert audits == [(f"token:{token_id}",)]  # once: the second revoke changed nothing
