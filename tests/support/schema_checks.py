"""The schemathesis check of the whole OpenAPI schema, shared by
``tests/backend/test_schemathesis.py`` (SQLite) and
``tests/reliability/test_schemathesis_postgres.py`` (PostgreSQL)."""

from __future__ import annotations

import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from backend.store.datasets import create_dataset
from backend.store.demonstrations import DemonstrationFilter
from support.api import Api

SCOPES = ["read", "write", "jobs", "teleop:lockstep"]
"""Every scope: the admin's token reaches every operation."""


def seed(api: Api) -> None:
    """An admin ``root``, a contractor, three clips, a demonstration and a dataset of it."""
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


def check_operation(
    operation,  # noqa: ANN001
    headers: dict[str, str],
    statuses: dict[int, int],
    *,
    examples: int,
) -> None:
    """``examples`` generated requests to one operation; raises on a failed check and counts
    the answers' statuses into ``statuses``."""
    # Some rules no static schema can say, so a schema-valid request may rightly be a 422: a
    # sketch's length must equal its clip's; a job's config is checked against its kind's
    # schema, and kinds are plugins (extra_job_kinds).
    state_dependent = operation.path.endswith("/sketches") or (
        operation.method.upper() == "POST" and operation.path == "/api/v1/jobs"
    )
    excluded = [positive_data_acceptance] if state_dependent else []

    @given(case=operation.as_strategy())
    @settings(
        max_examples=examples,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    def check(case) -> None:  # noqa: ANN001
        response = case.call_and_validate(headers=headers, excluded_checks=excluded)
        statuses[response.status_code] = statuses.get(response.status_code, 0) + 1

    check()


def check_every_operation(api: Api, *, examples: int) -> tuple[list, list[str], dict[int, int]]:
    """Seed ``api`` (:func:`seed`), then check every operation of its schema with ``examples``
    requests each, signed in as ``root`` with every scope; disposes of the app's engine.
    Returns the operations, one failure message per failing operation, and how many answers
    had each status."""
    try:
        seed(api)
        schema = schemathesis.openapi.from_asgi("/openapi.json", api.app)
        operations = [result.ok() for result in schema.get_all_operations()]
        failures = []
        statuses: dict[int, int] = {}
        for operation in operations:
            # A fresh token per operation: generated requests may revoke the one before.
            token = api.token("root", SCOPES, days=30)
            try:
                check_operation(
                    operation, {"Authorization": f"Bearer {token}"}, statuses, examples=examples
                )
            except Exception as exc:  # noqa: BLE001  # collect every operation's failure
                inner = "; ".join(repr(e)[:500] for e in getattr(exc, "exceptions", ()))
                failures.append(f"{operation.label}: {exc} {inner}".rstrip())
    finally:
        api.app.state.engine.dispose()
    return operations, failures, statuses
