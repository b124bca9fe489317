"""kill -9 of a worker mid-job, N times: the job resumes from its checkpoint on another
worker, runs to the end once, and promotes exactly one result (docs/reliability.md).

It reuses the real-worker fixtures of ``tests/backend/test_worker.py`` (the test-only
``test_counter`` kind, which checkpoints a counter like training checkpoints a model).
"""

from __future__ import annotations

import importlib.util
import json
import os
import random
import signal
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import select
from support.processes import alive

from backend.tables import AuditEntry, JobStatus

_path = Path(__file__).resolve().parents[1] / "backend" / "test_worker.py"
_spec = importlib.util.spec_from_file_location("_reliability_worker_helpers", _path)
assert _spec is not None and _spec.loader is not None
_w = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_w)
if str(_w.HERE) not in sys.path:  # jobkinds_testing lives there
    sys.path.insert(0, str(_w.HERE))
# The fixtures, under their own names (``sessions`` is tests/backend/conftest.py's).
_conftest_spec = importlib.util.spec_from_file_location(
    "_reliability_backend_conftest", _path.with_name("conftest.py")
)
assert _conftest_spec is not None and _conftest_spec.loader is not None
_conftest = importlib.util.module_from_spec(_conftest_spec)
_conftest_spec.loader.exec_module(_conftest)
sessions = _conftest.sessions
workers = _w.workers

pytestmark = pytest.mark.slow
RUNS = int(os.environ.get("REQUEST3D_RELIABILITY_RUNS", "1"))
"""How many times each kill test repeats (1 in the suite; docs/reliability.md)."""
STEPS = 30


@pytest.mark.parametrize("run", range(RUNS))
def test_kill_9_of_a_worker_mid_job_resumes_runs_once_promotes_once(
    sessions, workers, tmp_path: Path, run: int
) -> None:
    job_id = _w._enqueue(sessions, steps=STEPS, step_seconds=0.05)
    first = workers("first")
    kill_at = random.Random(run).randint(3, STEPS - 8)
    _w._wait(lambda: _w._job(sessions, job_id).step >= kill_at, 60, "progress")
    child = _w._pid(tmp_path, job_id, 1)
    first.send_signal(signal.SIGKILL)
    first.wait()
    killed_at = time.time()
    _w._wait(lambda: not alive(child), 10, "the orphaned job subprocess to die")
    checkpoint = json.loads((_w._out(tmp_path, job_id) / "counter.json").read_text())["count"]
    workers("second")
    job = _w._wait_status(sessions, job_id, "succeeded", "failed", timeout=90)
    runs = _w._runs(tmp_path, job_id)
    with sessions() as s:
        promoted = s.scalars(select(AuditEntry).where(AuditEntry.action == "test.promote")).all()
    finished = [r for r in runs if "start" not in r]
    print(
        f"RELIABILITY kill-worker run={run} killed_at_step>={kill_at} checkpoint={checkpoint} "
        f"status={job.status.value} attempts={job.attempts} "
        f"resumed_from={(job.result or {}).get('resumed_from')} "
        f"finished_runs={len(finished)} promoted={len(promoted)}"
    )
    assert job.status == JobStatus.succeeded, job.error
    assert job.attempts == 2 and job.result["count"] == STEPS
    assert job.result["resumed_from"] == checkpoint >= kill_at - 1
    assert [r["attempt"] for r in runs] == [1, 2, 2]  # attempt 1 never finished
    assert runs[1]["t"] >= killed_at + _w.LEASE_S * 0.5  # only after the lease ran out
    assert [p.target for p in promoted] == [f"job:{job_id}"]  # exactly one promotion
