"""The settings object: documented, embedded defaults, PostgreSQL switches mode."""

from __future__ import annotations

import base64
import random
import secrets
from pathlib import Path

import pytest
from pydantic import ValidationError
from support.server import REPO_ROOT

from backend.core.config import Settings


def test_every_setting_is_documented() -> None:
    undocumented = [
        name
        for name, field in Settings.model_fields.items()
        if not (field.description and len(field.description) > 15)
    ]
    assert undocumented == [], f"settings without a description: {undocumented}"


def test_every_setting_is_in_the_settings_doc() -> None:
    doc = (REPO_ROOT / "docs" / "settings.md").read_text()
    missing = [n for n in Settings.model_fields if f"REQUEST3D_{n.upper()}" not in doc]
    assert missing == [], f"docs/settings.md does not list: {missing}"


def test_embedded_defaults(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.chdir(tmp_path)
    for key in ("REQUEST3D_DATA_DIR", "REQUEST3D_DATABASE_URL", "REQUEST3D_ARTIFACTS_DIR"):
        monkeypatch.delenv(key, raising=False)
    settings = Settings()
    assert settings.data_dir == Path("./var")
    assert settings.resolved_database_url == f"sqlite:///{(tmp_path / 'var/request3d.db')}"
    assert settings.resolved_artifacts_dir == tmp_path / "var" / "artifacts"
    assert settings.is_embedded and settings.run_embedded_worker
    assert (settings.host, settings.port) == ("127.0.0.1", 8000)


def test_environment_prefix(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("REQUEST3D_DATA_DIR", str(tmp_path / "d"))
    monkeypatch.setenv("REQUEST3D_PORT", "8123")
    settings = Settings()
    assert settings.data_dir == tmp_path / "d" and settings.port == 8123
    assert settings.resolved_database_url.endswith("/d/request3d.db")


def test_postgres_url_switches_to_scaled_mode(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REQUEST3D_DATABASE_URL", "postgresql+psycopg://u@db:5432/request3d")
    monkeypatch.setenv("REQUEST3D_SECRET_KEY", secrets.token_urlsafe(32))
    settings = Settings()
    assert not settings.is_embedded
    assert not settings.run_embedded_worker
    assert settings.resolved_database_url == "postgresql+psycopg://u@db:5432/request3d"


def test_scaled_mode_requires_a_real_secret(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REQUEST3D_DATABASE_URL", "postgresql+psycopg://u@db:5432/request3d")
    monkeypatch.delenv("REQUEST3D_SECRET_KEY", raising=False)
    with pytest.raises(ValidationError, match="SECRET_KEY is required"):
        Settings()
    monkeypatch.setenv("REQUEST3D_SECRET_KEY", "changethis")
    with pytest.raises(ValidationError, match="not a placeholder"):
        Settings()


@pytest.mark.parametrize(
    "key",
    [
        "a" * 32,  # issue 26: 32 identical characters passed
        "changeme-changeme-changeme-changeme",  # issue 26: passed
        "test-secret-key-" + "x" * 32,
        "0123456789abcdef" * 3,
        "password" * 8,
    ],
)
def test_low_entropy_secret_keys_are_refused(monkeypatch: pytest.MonkeyPatch, key: str) -> None:
    monkeypatch.setenv("REQUEST3D_DATABASE_URL", "postgresql+psycopg://u@db:5432/request3d")
    monkeypatch.setenv("REQUEST3D_SECRET_KEY", key)
    with pytest.raises(ValidationError, match="secrets.token_urlsafe"):
        Settings()


@pytest.mark.parametrize(
    ("encoding", "size"), [("urlsafe", 24), ("urlsafe", 48), ("hex", 16), ("hex", 32)]
)
def test_generated_secret_keys_pass(
    monkeypatch: pytest.MonkeyPatch, encoding: str, size: int
) -> None:
    # Keys as `secrets.token_urlsafe` / `token_hex` make them, from fixed random bytes: the
    # same keys on every run and in every pytest-xdist worker (which must collect the same
    # test ids), and no rare unlucky draw.
    for seed in range(5):
        raw = random.Random(seed).randbytes(size)
        key = (
            raw.hex() if encoding == "hex" else base64.urlsafe_b64encode(raw).rstrip(b"=").decode()
        )
        monkeypatch.setenv("REQUEST3D_DATABASE_URL", "postgresql+psycopg://u@db:5432/request3d")
        monkeypatch.setenv("REQUEST3D_SECRET_KEY", key)
        assert Settings().secret_key.get_secret_value() == key


def test_embedded_secret_is_generated_once(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path)
    first = settings.signing_key()
    assert len(first) >= 32
    assert Settings(data_dir=tmp_path).signing_key() == first
    assert (tmp_path / "secret_key").stat().st_mode & 0o077 == 0
