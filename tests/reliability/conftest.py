"""The reliability harness (docs/reliability.md): short in the suite, full on demand with
``REQUEST3D_RELIABILITY_RUNS=19 .venv/bin/python -m pytest -n 0 tests/reliability``."""

from __future__ import annotations

import pytest  # noqa: E402
from support.api import Api, build_api  # noqa: E402


@pytest.fixture
def api(tmp_path, database_url: str):  # noqa: ANN001, ANN201
    """An app on a fresh real database (SQLite and PostgreSQL)."""
    built: Api = build_api(tmp_path, database_url)
    yield built
    built.app.state.engine.dispose()
