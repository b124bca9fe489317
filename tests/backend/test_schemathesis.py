"""Property-based API testing from the OpenAPI schema: no 5xx, responses match the schema.

Every operation gets a few generated requests (valid and invalid), signed in as an admin
with every scope; bounded to about a minute on SQLite.
"""

from __future__ import annotations

from pathlib import Path

from support.api import build_api
from support.schema_checks import check_every_operation

EXAMPLES_PER_OPERATION = 10


def test_api_conforms_to_its_schema(tmp_path: Path) -> None:
    api = build_api(tmp_path, f"sqlite:///{tmp_path / 'request3d.db'}")
    operations, failures, statuses = check_every_operation(api, examples=EXAMPLES_PER_OPERATION)
    assert len(operations) > 40
    assert not failures, "\n\n".join(failures)
    # The run exercised the handlers, not just authentication.
    assert sum(n for code, n in statuses.items() if code < 300) > len(operations), statuses
    print("status counts:", dict(sorted(statuses.items())))


def test_operation_ids_are_the_handlers_names(tmp_path: Path) -> None:
    api = build_api(tmp_path, f"sqlite:///{tmp_path / 'ids.db'}")
    operations = [
        (op["operationId"], method, path)
        for path, methods in api.app.openapi()["paths"].items()
        for method, op in methods.items()
    ]
    ids = [op_id for op_id, _, _ in operations]
    assert len(ids) > 50 and len(set(ids)) == len(ids), "operationIds must be unique"
    # Short names a generated client can use (not list_models_api_v1_models_get).
    assert max(len(op_id) for op_id in ids) <= 40, max(ids, key=len)
    assert ("list_models", "get", "/api/v1/models") in operations
