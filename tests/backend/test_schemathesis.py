"""Property-based API testing from the OpenAPI schema: no 5xx, responses match the schema.

Every operation gets a few generated requests (valid and invalid), signed in as an admin
with every scope; bounded to about a minute on SQLite.
"""

from __future__ import annotations

from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance
from support.api import Api, build_api

from backend.store.datasets import create_dataset
from backend.store.demonstrations import DemonstrationFilter

EXAMPLES_PER_OPERATION = 10


def _seed(api: Api) -> None:
    admin = api.user("root", "admin")
    api.user("ann", "contractor")
    api.clips(3)
    demo = api.demonstration(admin.id, steps=5)
    with api.db() as session:
        create_dataset(
            session,
            name="seed",
            selection=DemonstrationFilter(ids=(demo,)),
            test_fraction=0.0,
            split_seed=0,
        )


def _run(operation, headers: dict[str, str], statuses: dict[int, int]) -> None:  # noqa: ANN001
    # Some rules no static schema can say, so a schema-valid request may rightly be a 422: a
    # sketch's length must equal its clip's; a job's config is checked against its kind's
    # schema, and kinds are plugins (extra_job_kinds).
    state_dependent = operation.path.endswith("/sketches") or (
        operation.method.upper() == "POST" and operation.path == "/api/v1/jobs"
    )
    excluded = [positive_data_acceptance] if state_dependent else []

    @given(case=operation.as_strategy())
    @settings(
        max_examples=EXAMPLES_PER_OPERATION,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    def check(case) -> None:  # noqa: ANN001
        response = case.call_and_validate(headers=headers, excluded_checks=excluded)
        statuses[response.status_code] = statuses.get(response.status_code, 0) + 1

    check()


def test_api_conforms_to_its_schema(tmp_path: Path) -> None:
    api = build_api(tmp_path, f"sqlite:///{tmp_path / 'request3d.db'}")
    _seed(api)
    schema = schemathesis.openapi.from_asgi("/openapi.json", api.app)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) > 40
    failures = []
    statuses: dict[int, int] = {}
    for operation in operations:
        # A fresh token per operation: generated requests may revoke the one before.
        token = api.token("root", ["read", "write", "jobs", "teleop:lockstep"], days=30)
        try:
            _run(operation, {"Authorization": f"Bearer {token}"}, statuses)
        except Exception as exc:  # noqa: BLE001  # collect every operation's failure
            failures.append(f"{operation.label}: {exc}")
    api.app.state.engine.dispose()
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
