"""A database belongs to one artifact store: a server or worker given another is refused at
start-up with a message that says what to fix (issue 26: two servers with different artifact
folders on one PostgreSQL database answered /sketch-queue/next with 500)."""

from __future__ import annotations

from pathlib import Path

import pytest
from support.api import build_api, make_settings

from backend.main import create_app


def test_a_second_server_with_another_artifact_folder_is_refused(
    tmp_path: Path, postgres_url: str
) -> None:
    from backend.deployment import StoreMismatch

    first = build_api(tmp_path / "a", postgres_url)
    try:
        with pytest.raises(StoreMismatch, match="REQUEST3D_ARTIFACTS_DIR") as refused:
            create_app(make_settings(tmp_path / "b" / "data", postgres_url))
        assert str(first.store.root) in str(refused.value)
        # A server that shares the store is welcome.
        shared = create_app(
            make_settings(tmp_path / "c", postgres_url, artifacts_dir=first.store.root)
        )
        shared.state.engine.dispose()
    finally:
        first.app.state.engine.dispose()


def test_a_worker_with_another_artifact_folder_is_refused(tmp_path: Path, sqlite_url: str) -> None:
    from backend.deployment import StoreMismatch
    from backend.worker import run_worker

    first = build_api(tmp_path / "a", sqlite_url)
    first.app.state.engine.dispose()
    settings = make_settings(tmp_path / "b", sqlite_url)
    with pytest.raises(StoreMismatch):
        run_worker(settings, once=True, install_signal_handlers=False)
