"""schemathesis over the whole schema on PostgreSQL: no 5xx, responses match the schema.

``tests/backend/test_schemathesis.py`` runs it on SQLite (10 examples per operation); this
runs the same seeding and per-operation check (``support.schema_checks``) on a fresh
PostgreSQL database, with fewer examples in the suite (3) and that file's 10 when
``REQUEST3D_RELIABILITY_RUNS`` > 1 (docs/reliability.md).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from support.api import build_api
from support.schema_checks import check_every_operation

pytestmark = [pytest.mark.slow, pytest.mark.postgres]
RUNS = int(os.environ.get("REQUEST3D_RELIABILITY_RUNS", "1"))
EXAMPLES = 3 if RUNS <= 1 else 10


def test_api_conforms_to_its_schema_on_postgresql(tmp_path: Path, postgres_url: str) -> None:
    api = build_api(tmp_path, postgres_url)
    operations, failures, statuses = check_every_operation(api, examples=EXAMPLES)
    assert len(operations) > 40
    tried = sum(statuses.values())
    server_errors = sum(n for code, n in statuses.items() if code >= 500)
    print(
        f"RELIABILITY schemathesis-postgresql operations={len(operations)} "
        f"examples_per_operation={EXAMPLES} tried={tried} failed_operations={len(failures)} "
        f"5xx={server_errors} statuses={dict(sorted(statuses.items()))}"
    )
    assert not failures, "\n\n".join(failures)
    assert sum(n for code, n in statuses.items() if code < 300) > len(operations), statuses
