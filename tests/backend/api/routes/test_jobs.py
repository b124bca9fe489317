"""The jobs routes on real SQLite and PostgreSQL, and once end to end through `request3d serve`."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from support import SECRET_KEY
from support.server import REPO_ROOT, start_server, stop_server

from backend.accounts import create_token, create_user
from backend.core.config import Settings
from backend.core.db import transaction
from backend.jobs import queue
from backend.main import create_app
from backend.migrate import upgrade
from backend.tables import AuditEntry, Job, JobStatus, Role, User

KINDS_DIR = REPO_ROOT / "tests" / "backend"  # where jobkinds_testing.py lives
BUILTIN_KINDS = {
    "train_dynamics",
    "evaluate_dynamics",
    "synthesize_queries",
    "train_reward",
    "train_sparse_reward",
    "evaluate_agent",
}


class Api:
    """A TestClient on the real app plus bearer tokens for one user per role."""

    def __init__(self, client: TestClient, tokens: dict[str, str], users: dict[str, int]) -> None:
        self.client = client
        self.tokens = tokens
        self.users = users

    def __call__(self, method: str, path: str, who: str | None = "researcher", **kw):
        headers = kw.pop("headers", {})
        if who is not None:
            headers["Authorization"] = f"Bearer {self.tokens[who]}"
        return self.client.request(method, f"/api/v1{path}", headers=headers, **kw)

    @property
    def app(self):
        return self.client.app


@pytest.fixture
def api(database_url: str, tmp_path: Path) -> Iterator[Api]:
    upgrade(database_url)
    settings = Settings(
        data_dir=tmp_path / "data",
        database_url=database_url,
        secret_key=SECRET_KEY,
        extra_job_kinds=["jobkinds_testing"],
    )
    app = create_app(settings)
    tokens, users = {}, {}
    with transaction(app.state.sessionmaker) as s:
        for name, role, scopes in [
            ("researcher", Role.researcher, ["read", "jobs"]),
            ("researcher2", Role.researcher, ["read", "jobs"]),
            ("reader", Role.researcher, ["read"]),
            ("operator", Role.operator, ["read", "jobs"]),
            ("contractor", Role.contractor, ["write"]),
        ]:
            user = User(username=name, role=role)  # token-only: no password to hash
            s.add(user)
            s.flush()
            _, tokens[name] = create_token(s, user=user, scopes=scopes)
            users[name] = user.id
    with TestClient(app) as client:
        yield Api(client, tokens, users)
    app.state.engine.dispose()


def _jobs_count(api: Api) -> int:
    with api.app.state.sessionmaker() as s:
        return s.scalar(select(func.count()).select_from(Job))


def _launch(api: Api, who: str = "researcher", **config) -> dict:
    r = api("POST", "/jobs", who, json={"kind": "test_counter", "config": config})
    assert r.status_code == 201, r.text
    return r.json()


def test_kinds_publish_schemas_and_resolved_presets(api: Api) -> None:
    r = api("GET", "/jobs/kinds")
    assert r.status_code == 200
    kinds = {k["kind"]: k for k in r.json()}
    assert BUILTIN_KINDS | {"test_counter"} <= set(kinds)
    counter = kinds["test_counter"]
    assert counter["schema"]["additionalProperties"] is False
    assert "steps" in counter["schema"]["properties"]
    assert counter["presets"]["tiny"]["steps"] == 3 and counter["presets"]["small"]["steps"] == 5
    for kind in BUILTIN_KINDS:
        assert kinds[kind]["presets"], kind
        assert kinds[kind]["schema"]["type"] == "object"


def test_launch_stores_the_resolved_config_and_audits(api: Api) -> None:
    job = _launch(api, preset="tiny", step_seconds=0.5)
    assert job["status"] == "queued" and job["attempts"] == 0 and job["max_attempts"] == 3
    assert job["config"]["steps"] == 3 and job["config"]["step_seconds"] == 0.5
    assert job["config"]["preset"] == "tiny" and job["created_by"] == api.users["researcher"]
    assert job["progress"] == {"step": 0, "total_steps": None, "fraction": None, "part": None}
    with api.app.state.sessionmaker() as s:
        entry = s.scalar(select(AuditEntry).where(AuditEntry.action == "job.create"))
    assert entry.target == f"job:{job['id']}" and entry.user_id == api.users["researcher"]


INVALID_LAUNCHES = [
    ({"kind": "test_counter", "config": {"bogus": 1}}, ["body", "config", "bogus"]),
    ({"kind": "test_counter", "config": {"steps": 0}}, ["body", "config", "steps"]),
    ({"kind": "test_counter", "config": {"steps": "many"}}, ["body", "config", "steps"]),
    ({"kind": "test_counter", "config": {"preset": "huge"}}, ["body", "config", "preset"]),
    ({"kind": "nope", "config": {}}, ["body", "kind"]),
    ({"kind": "test_counter", "config": {}, "extra": 1}, ["body", "extra"]),
    ({"kind": "test_counter", "config": [1]}, ["body", "config"]),
    ({"kind": "test_counter", "priority": 1000}, ["body", "priority"]),
]


def test_invalid_launch_is_422_in_the_error_shape_and_stores_nothing(api: Api) -> None:
    for body, loc in INVALID_LAUNCHES:
        r = api("POST", "/jobs", json=body)
        assert r.status_code == 422, (body, r.text)
        error = r.json()["error"]
        assert error["code"] == "validation_error" and error["status"] == 422
        assert error["details"][0]["loc"] == loc, (body, error)
    assert _jobs_count(api) == 0


def test_evaluating_a_reward_member_the_ensemble_lacks_is_refused_at_launch(api: Api) -> None:
    from backend.store.registry import register_model

    with transaction(api.app.state.sessionmaker) as s:
        dyn = register_model(s, kind="dynamics", checkpoint_artifact="0" * 64).id
        two = {"members": [{"losses/test": 0.1}, {"losses/test": 0.2}]}
        rew = register_model(s, kind="reward", checkpoint_artifact="1" * 64, metrics=two).id
    config = {"agent": "mpc", "dynamics_model_id": dyn, "reward_model_id": rew, "preset": "tiny"}
    refused = api(
        "POST",
        "/jobs",
        json={"kind": "evaluate_agent", "config": {**config, "reward_members": [1, 2]}},
    )
    assert refused.status_code == 422, refused.text
    error = refused.json()["error"]
    assert error["details"][0]["loc"] == ["body", "config", "reward_members"]
    assert "has 2 members (0 to 1); no member 2" in error["message"]
    assert _jobs_count(api) == 0
    ok = api(
        "POST",
        "/jobs",
        json={"kind": "evaluate_agent", "config": {**config, "reward_members": [1]}},
    )
    assert ok.status_code == 201, ok.text


def test_permissions(api: Api) -> None:
    body = {"kind": "test_counter", "config": {}}
    assert api("POST", "/jobs", None, json=body).status_code == 401
    assert api("GET", "/jobs", None).status_code == 401
    assert api("POST", "/jobs", "contractor", json=body).status_code == 403
    assert api("GET", "/jobs", "contractor").status_code == 403
    assert api("GET", "/jobs/kinds", "contractor").status_code == 403
    assert api("POST", "/jobs", "reader", json=body).status_code == 403  # no "jobs" scope
    assert api("GET", "/jobs", "reader").status_code == 200
    assert _jobs_count(api) == 0
    job = _launch(api)
    # Only the launcher, operators and admins change a job.
    r = api("POST", f"/jobs/{job['id']}/cancel", "researcher2")
    assert r.status_code == 403 and r.json()["error"]["code"] == "forbidden"
    assert api("POST", f"/jobs/{job['id']}/cancel", "operator").status_code == 200


def test_list_filters_and_pages(api: Api) -> None:
    ids = [_launch(api)["id"] for _ in range(3)]
    other = _launch(api, "operator")["id"]
    api("POST", f"/jobs/{ids[0]}/cancel")
    page = api("GET", "/jobs", params={"limit": 2}).json()
    assert page["total"] == 4 and [j["id"] for j in page["items"]] == [other, ids[2]]
    page = api("GET", "/jobs", params={"limit": 2, "offset": 2}).json()
    assert [j["id"] for j in page["items"]] == [ids[1], ids[0]]
    page = api("GET", "/jobs", params={"status": "cancelled"}).json()
    assert [j["id"] for j in page["items"]] == [ids[0]]
    page = api("GET", "/jobs", params=[("status", "queued"), ("status", "cancelled")]).json()
    assert page["total"] == 4
    page = api("GET", "/jobs", params={"created_by": api.users["operator"]}).json()
    assert [j["id"] for j in page["items"]] == [other]
    assert api("GET", "/jobs", params={"kind": "train_dynamics"}).json()["total"] == 0
    assert api("GET", "/jobs", params={"status": "bogus"}).status_code == 422
    assert api("GET", "/jobs", params={"limit": 100_000}).status_code == 422


def test_detail_shows_progress_metrics_history_and_log_tail(api: Api) -> None:
    job_id = _launch(api)["id"]
    sessions = api.app.state.sessionmaker
    with transaction(sessions) as s:
        lease = queue.claim(s, worker_id="w", lease_seconds=30)
    with transaction(sessions) as s:
        queue.heartbeat(
            s,
            lease,
            lease_seconds=30,
            step=2,
            total_steps=8,
            metrics={"losses/train": 0.5},
            metric_rows=[(1, {"losses/train": 0.9}), (2, {"losses/train": 0.5})],
            log_text="\n".join(f"line {i}" for i in range(10)),
        )
    with transaction(sessions) as s:
        queue.heartbeat(s, lease, lease_seconds=30, log_text="line 10\nline 11")
    r = api("GET", f"/jobs/{job_id}", params={"log_lines": 5})
    assert r.status_code == 200
    job = r.json()
    assert job["status"] == "running" and job["worker_id"] == "w" and job["attempts"] == 1
    assert job["progress"] == {"step": 2, "total_steps": 8, "fraction": 0.25, "part": None}
    assert job["metrics"] == {"losses/train": 0.5}
    assert [(p["step"], p["metrics"]["losses/train"]) for p in job["metrics_history"]] == [
        (1, 0.9),
        (2, 0.5),
    ]
    assert job["logs_tail"] == ["line 7", "line 8", "line 9", "line 10", "line 11"]
    chunks = api("GET", f"/jobs/{job_id}/logs").json()
    assert len(chunks) == 2 and chunks[1]["text"] == "line 10\nline 11"
    assert api("GET", f"/jobs/{job_id}/logs", params={"after": chunks[0]["id"]}).json() == [
        chunks[1]
    ]
    r = api("GET", "/jobs/999999")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"


def test_cancel_and_retry(api: Api) -> None:
    job_id = _launch(api)["id"]
    r = api("POST", f"/jobs/{job_id}/retry")
    assert r.status_code == 409 and r.json()["error"]["code"] == "job_not_retryable"
    r = api("POST", f"/jobs/{job_id}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    r = api("POST", f"/jobs/{job_id}/cancel")
    assert r.status_code == 409 and r.json()["error"]["code"] == "job_finished"
    out = api.app.state.settings.resolved_jobs_dir / str(job_id) / "out"
    out.mkdir(parents=True)
    (out / "checkpoint").write_text("x")
    r = api("POST", f"/jobs/{job_id}/retry")
    assert r.status_code == 200 and r.json()["status"] == "queued"
    assert (out / "checkpoint").exists()  # resumes by default
    api("POST", f"/jobs/{job_id}/cancel")
    r = api("POST", f"/jobs/{job_id}/retry", json={"from_scratch": True})
    assert r.status_code == 200 and not out.exists()
    assert api("POST", f"/jobs/{job_id}/retry", json={"bogus": 1}).status_code == 422
    # The flag that deletes the folder must be a real boolean, not "yes" or 1.
    for loose in ("yes", 1, "true"):
        assert api("POST", f"/jobs/{job_id}/retry", json={"from_scratch": loose}).status_code == 422
    # A running job is cancelled through its worker.
    with transaction(api.app.state.sessionmaker) as s:
        queue.claim(s, worker_id="w", lease_seconds=30)
    assert api("POST", f"/jobs/{job_id}/cancel").json()["status"] == "cancelling"
    assert api("POST", "/jobs/999999/cancel").status_code == 404
    with api.app.state.sessionmaker() as s:
        actions = s.scalars(select(AuditEntry.action).where(AuditEntry.action.like("job.%")))
        assert sorted(actions) == sorted(
            ["job.create", "job.cancel", "job.retry", "job.cancel", "job.retry", "job.cancel"]
        )


def test_launch_through_the_server_runs_on_the_embedded_worker(tmp_path: Path) -> None:
    """`request3d serve` on SQLite: a job launched over HTTP runs on the worker beside it."""
    env = {
        "REQUEST3D_EXTRA_JOB_KINDS": '["jobkinds_testing"]',
        "REQUEST3D_JOB_POLL_SECONDS": "0.1",
        "REQUEST3D_JOB_HEARTBEAT_SECONDS": "0.2",
        "PYTHONPATH": os.pathsep.join([str(KINDS_DIR), os.environ.get("PYTHONPATH", "")]),
    }
    server = start_server(tmp_path / "data", extra_env=env)
    try:
        settings = Settings(data_dir=tmp_path / "data")
        from backend.core.db import make_engine, make_sessionmaker

        engine = make_engine(settings.resolved_database_url)
        with transaction(make_sessionmaker(engine)) as s:
            user = create_user(s, username="res", role=Role.researcher, password="p" * 12)
            _, token = create_token(s, user=user, scopes=["read", "jobs"])
        engine.dispose()
        client = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"})
        r = client.post(
            "/api/v1/jobs", json={"kind": "test_counter", "config": {"steps": 4, "noisy": True}}
        )
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            job = client.get(f"/api/v1/jobs/{job_id}").json()
            if job["status"] in ("succeeded", "failed"):
                break
            time.sleep(0.2)
        assert job["status"] == JobStatus.succeeded, job
        assert job["result"] == {"count": 4, "resumed_from": 0}
        assert job["progress"]["fraction"] == 1.0 and "counted 4" in job["logs_tail"]
        assert [p["step"] for p in job["metrics_history"]] == [1, 2, 3, 4]
    finally:
        stop_server(server)
