"""Project-level promises: README quick start matches CI, compose file is sound."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent


def _quick_start_commands() -> list[str]:
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```(?:sh|bash|console)?\n(.*?)```", section, flags=re.S)
    return [line.strip() for b in blocks for line in b.splitlines() if line.strip()]


def test_quick_start_is_exactly_two_commands() -> None:
    commands = _quick_start_commands()
    assert len(commands) == 2, commands
    assert "serve" in commands[0] and "test" in commands[1]


def test_ci_runs_the_readme_test_command_verbatim() -> None:
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    test_command = _quick_start_commands()[1]
    assert test_command in [line.strip() for line in ci]


def test_compose_services_healthchecks_and_dependencies() -> None:
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"db", "api", "worker"} <= set(services)
    db = services["db"]
    assert db["image"].startswith("postgres")
    assert "pg_isready" in " ".join(db["healthcheck"]["test"])
    for name in ("api", "worker"):
        assert services[name]["depends_on"]["db"]["condition"] == "service_healthy"
        env = services[name]["environment"]
        assert env["REQUEST3D_DATABASE_URL"].startswith("postgresql+psycopg://")
        assert ":?" in env["REQUEST3D_SECRET_KEY"]  # fails fast when the secret is missing
        mounts = [v.split(":")[0] for v in services[name]["volumes"]]
        assert "artifacts" in mounts
    assert "db upgrade" in " ".join(services["api"]["command"])
    assert "worker" in services["worker"]["command"]
    assert "healthcheck" in services["api"]
    assert "artifacts" in compose["volumes"]
    assert (ROOT / "Dockerfile").exists()
