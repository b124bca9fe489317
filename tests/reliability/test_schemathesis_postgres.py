"""schemathesis over the whole schema on PostgreSQL: no 5xx, responses match the schema.

``tests/backend/test_schemathesis.py`` runs it on SQLite (10 examples per operation); this
reuses its seeding and its per-operation check on a fresh PostgreSQL database, with fewer
examples in the suite (3) and that file's 10 when ``REQUEST3D_RELIABILITY_RUNS`` > 1
(docs/reliability.md).
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest
import schemathesis
from support.api import build_api

_path = Path(__file__).resolve().parents[1] / "backend" / "test_schemathesis.py"
_spec = importlib.util.spec_from_file_location("_reliability_schemathesis_helpers", _path)
assert _spec is not None and _spec.loader is not None
_s = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_s)

pytestmark = [pytest.mark.slow, pytest.mark.postgres]
RUNS = int(os.environ.get("REQUEST3D_RELIABILITY_RUNS", "1"))
EXAMPLES = 3 if RUNS <= 1 else 10


def test_api_conforms_to_its_schema_on_postgresql(tmp_path: Path, postgres_url: str) -> None:
    _s.EXAMPLES_PER_OPERATION = EXAMPLES  # read by _s._run at each call
    api = build_api(tmp_path, postgres_url)
    try:
        _s._seed(api)
        schema = schemathesis.openapi.from_asgi("/openapi.json", api.app)
        operations = [result.ok() for result in schema.get_all_operations()]
        assert len(operations) > 40
        failures = []
        statuses: dict[int, int] = {}
        for operation in operations:
            # A fresh token per operation: generated requests may revoke the one before.
            token = api.token("root", ["read", "write", "jobs", "teleop:lockstep"], days=30)
            try:
                _s._run(operation, {"Authorization": f"Bearer {token}"}, statuses)
            except Exception as exc:  # noqa: BLE001  # collect every operation's failure
                inner = "; ".join(repr(e)[:500] for e in getattr(exc, "exceptions", ()))
                failures.append(f"{operation.label}: {exc} {inner}")
    finally:
        api.app.state.engine.dispose()
    tried = sum(statuses.values())
    server_errors = sum(n for code, n in statuses.items() if code >= 500)
    print(
        f"RELIABILITY schemathesis-postgresql operations={len(operations)} "
        f"examples_per_operation={EXAMPLES} tried={tried} failed_operations={len(failures)} "
        f"5xx={server_errors} statuses={dict(sorted(statuses.items()))}"
    )
    assert not failures, "\n\n".join(failures)
    assert sum(n for code, n in statuses.items() if code < 300) > len(operations), statuses
