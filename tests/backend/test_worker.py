"""Real `request3d worker` processes on real SQLite and PostgreSQL.

They run the test-only ``test_counter`` kind (``jobkinds_testing.py``), which checkpoints a
counter like a training job checkpoints its model, so that SIGKILL, resume, cancel and
races are quick to test.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker
from support import SECRET_KEY
from support.processes import alive

from backend.core.db import transaction
from backend.jobs import queue
from backend.jobs.kinds import get_kind, load_kinds
from backend.jobs.runner import build_command
from backend.tables import AuditEntry, Job, JobLog, JobMetric, JobStatus

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
LEASE_S = 1.5


@pytest.fixture
def workers(database_url: str, tmp_path: Path) -> Iterator[Callable[..., subprocess.Popen]]:
    """Start `request3d worker` processes; all are stopped at the end of the test."""
    started: list[subprocess.Popen] = []

    def start(name: str = "w", path_first: Path | None = None, **settings: str) -> subprocess.Popen:
        env = {
            **os.environ,
            "REQUEST3D_DATABASE_URL": database_url,
            "REQUEST3D_DATA_DIR": str(tmp_path / "data"),
            "REQUEST3D_JOBS_DIR": str(tmp_path / "data" / "jobs"),
            "REQUEST3D_SECRET_KEY": SECRET_KEY,
            "REQUEST3D_EXTRA_JOB_KINDS": '["jobkinds_testing"]',
            "REQUEST3D_JOB_LEASE_SECONDS": str(LEASE_S),
            "REQUEST3D_JOB_HEARTBEAT_SECONDS": "0.2",
            "REQUEST3D_JOB_POLL_SECONDS": "0.1",
            "REQUEST3D_JOB_RETRY_DELAY_SECONDS": "0",
            "REQUEST3D_JOB_CANCEL_GRACE_SECONDS": "0.5",
            "REQUEST3D_LOG_LEVEL": "info",
            "PYTHONPATH": os.pathsep.join(
                [*([str(path_first)] if path_first else []), str(HERE), str(REPO)]
            ),
        }
        env.update({f"REQUEST3D_{k.upper()}": v for k, v in settings.items()})
        log = (tmp_path / f"worker-{name}-{len(started)}.log").open("w")
        process = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "worker"],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=tmp_path,
        )
        started.append(process)
        return process

    yield start
    for process in started:
        if process.poll() is None:
            process.kill()
            process.wait()


def _enqueue(sessions: sessionmaker[Session], max_attempts: int = 3, **config) -> int:
    load_kinds(["jobkinds_testing"])
    resolved = get_kind("test_counter").resolve(config).model_dump(mode="json")
    with transaction(sessions) as s:
        return queue.enqueue(s, kind="test_counter", config=resolved, max_attempts=max_attempts).id


def _job(sessions: sessionmaker[Session], job_id: int) -> Job:
    with sessions() as s:
        return s.get(Job, job_id)


def _wait(predicate: Callable[[], bool], timeout: float = 30.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout}s waiting for {what or predicate}")


def _wait_status(sessions, job_id: int, *statuses: str, timeout: float = 30.0) -> Job:
    _wait(lambda: _job(sessions, job_id).status in statuses, timeout, f"job in {statuses}")
    return _job(sessions, job_id)


def _out(tmp_path: Path, job_id: int) -> Path:
    return tmp_path / "data" / "jobs" / str(job_id) / "out"


def _runs(tmp_path: Path, job_id: int) -> list[dict]:
    path = _out(tmp_path, job_id) / "runs.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def _pid(tmp_path: Path, job_id: int, attempt: int) -> int:
    path = _out(tmp_path, job_id) / f"pid.{attempt}"
    _wait(path.exists, 20, f"pid file of attempt {attempt}")
    return int(path.read_text())


def test_worker_runs_a_job_streams_progress_and_promotes(
    sessions: sessionmaker[Session], workers, tmp_path: Path
) -> None:
    job_id = _enqueue(sessions, steps=6, step_seconds=0.05, noisy=True)
    workers()
    job = _wait_status(sessions, job_id, "succeeded", "failed")
    assert job.status == JobStatus.succeeded, job.error
    assert job.result == {"count": 6, "resumed_from": 0}
    assert (job.step, job.total_steps, job.attempts) == (6, 6, 1)
    assert job.metrics == {"losses/count": 6.0}
    with sessions() as s:
        steps = s.scalars(select(JobMetric.step).where(JobMetric.job_id == job_id)).all()
        logs = "\n".join(s.scalars(select(JobLog.text).where(JobLog.job_id == job_id)))
        promoted = s.scalars(select(AuditEntry).where(AuditEntry.action == "test.promote")).all()
    assert sorted(steps) == [1, 2, 3, 4, 5, 6]
    assert "counted 6" in logs and "test_counter" in logs
    assert [p.target for p in promoted] == [f"job:{job_id}"]
    # The job subprocess runs under the allocator of models.allocator (jemalloc: ./run
    # installs it).
    assert _runs(tmp_path, job_id)[0]["allocator"] == "jemalloc"


def test_a_chatty_job_log_is_cut_in_the_database_and_kept_whole_on_disk(
    sessions: sessionmaker[Session], workers, tmp_path: Path
) -> None:
    job_id = _enqueue(sessions, steps=300, noisy=True)
    workers(job_log_max_chars="500")
    job = _wait_status(sessions, job_id, "succeeded", "failed")
    assert job.status == JobStatus.succeeded, job.error
    with sessions() as s:
        rows = s.scalars(select(JobLog.text).where(JobLog.job_id == job_id)).all()
    logs = "\n".join(rows)
    cut = logs.index("[log cut:")
    assert logs.count("[log cut:") == 1
    assert "job_log_max_chars" in logs[cut:] and "output.log" in logs[cut:]
    assert len("".join(rows).split("\n[log cut:")[0]) <= 500  # the kept part fits the cap
    assert "counted 300" not in logs  # the end of the output never reached the database
    whole = (tmp_path / "data" / "jobs" / str(job_id) / "attempts" / "1" / "output.log").read_text()
    assert all(f"counted {n}\n" in whole for n in (1, 150, 300))


def test_two_workers_racing_never_run_a_job_twice(
    sessions: sessionmaker[Session], workers, tmp_path: Path
) -> None:
    ids = [_enqueue(sessions, steps=2, step_seconds=0.02) for _ in range(10)]
    workers("a")
    workers("b")
    for job_id in ids:
        _wait_status(sessions, job_id, "succeeded", "failed", timeout=90)
    jobs = [_job(sessions, i) for i in ids]
    assert {j.status for j in jobs} == {JobStatus.succeeded}
    assert {j.attempts for j in jobs} == {1}
    for job_id in ids:
        starts = [r for r in _runs(tmp_path, job_id) if "start" in r]
        assert len(starts) == 1, f"job {job_id} ran {len(starts)} times"
    assert len({j.worker_id for j in jobs}) == 2, "both workers should have taken jobs"


def test_killed_worker_job_resumes_from_its_checkpoint_on_another_worker(
    sessions: sessionmaker[Session], workers, tmp_path: Path
) -> None:
    job_id = _enqueue(sessions, steps=30, step_seconds=0.05)
    first = workers("first")
    _wait(lambda: _job(sessions, job_id).step >= 5, 30, "progress")
    child = _pid(tmp_path, job_id, 1)
    first.send_signal(signal.SIGKILL)
    first.wait()
    killed_at = time.time()
    # The job's subprocess dies with its worker (PR_SET_PDEATHSIG), so nothing runs on.
    _wait(lambda: not alive(child), 5, "the orphaned job subprocess to die")
    checkpoint = json.loads((_out(tmp_path, job_id) / "counter.json").read_text())["count"]
    assert _job(sessions, job_id).status == JobStatus.running  # until the lease expires
    workers("second")
    job = _wait_status(sessions, job_id, "succeeded", "failed", timeout=60)
    assert job.status == JobStatus.succeeded, job.error
    assert job.attempts == 2
    assert job.result["count"] == 30
    assert job.result["resumed_from"] == checkpoint >= 5
    runs = _runs(tmp_path, job_id)
    assert [r["attempt"] for r in runs] == [1, 2, 2]  # attempt 1 never finished
    assert runs[1]["t"] >= killed_at + LEASE_S * 0.5  # only after the lease ran out


def test_cancel_stops_the_subprocess(
    sessions: sessionmaker[Session], workers, tmp_path: Path
) -> None:
    job_id = _enqueue(sessions, steps=10_000, step_seconds=0.05, ignore_sigterm=True)
    workers()
    _wait(lambda: _job(sessions, job_id).step >= 2, 30, "progress")
    child = _pid(tmp_path, job_id, 1)
    with transaction(sessions) as s:
        assert queue.cancel(s, job_id).status == JobStatus.cancelling
    job = _wait_status(sessions, job_id, "cancelled", timeout=10)
    assert job.finished_at is not None and job.lease_token is None
    _wait(lambda: not alive(child), 5, "the cancelled subprocess to exit")  # SIGKILL after grace
    with sessions() as s:
        assert s.scalars(select(AuditEntry).where(AuditEntry.action == "test.promote")).all() == []


def test_failed_attempt_is_retried_then_the_job_can_be_retried_by_hand(
    sessions: sessionmaker[Session], workers, tmp_path: Path
) -> None:
    retried = _enqueue(sessions, steps=2, fail_attempts=1, max_attempts=2)
    exhausted = _enqueue(sessions, steps=2, fail_attempts=1, max_attempts=1)
    workers()
    job = _wait_status(sessions, retried, "succeeded", "failed")
    assert job.status == JobStatus.succeeded and job.attempts == 2 and job.error is None
    job = _wait_status(sessions, exhausted, "succeeded", "failed")
    assert job.status == JobStatus.failed and job.attempts == 1
    assert "failing attempt 1 on purpose" in job.error
    with transaction(sessions) as s:
        queue.retry(s, exhausted, extra_attempts=1)
    job = _wait_status(sessions, exhausted, "succeeded", "failed")
    assert job.status == JobStatus.succeeded and job.attempts == 2


def test_failed_promotion_promotes_nothing(
    sessions: sessionmaker[Session], workers, tmp_path: Path
) -> None:
    job_id = _enqueue(sessions, steps=2, fail_promote=True, max_attempts=1)
    workers()
    job = _wait_status(sessions, job_id, "succeeded", "failed")
    assert job.status == JobStatus.failed and "promotion fails on purpose" in job.error
    with sessions() as s:
        assert s.scalars(select(AuditEntry).where(AuditEntry.action == "test.promote")).all() == []


def test_stopped_worker_hands_its_job_back_without_using_an_attempt(
    sessions: sessionmaker[Session], workers, tmp_path: Path
) -> None:
    job_id = _enqueue(sessions, steps=20, step_seconds=0.05)
    first = workers("first")
    _wait(lambda: _job(sessions, job_id).step >= 3, 30, "progress")
    first.send_signal(signal.SIGTERM)
    assert first.wait(timeout=20) == 0
    job = _job(sessions, job_id)
    assert job.status == JobStatus.queued and job.attempts == 0
    workers("second")
    job = _wait_status(sessions, job_id, "succeeded", "failed")
    assert job.status == JobStatus.succeeded and job.attempts == 1
    assert job.result["resumed_from"] >= 3


def test_code_changed_under_a_worker_hands_the_job_back_and_restarts_it(
    sessions: sessionmaker[Session], workers, tmp_path: Path
) -> None:
    # An upgrade under a running worker: the job's subprocess runs the new code, the worker
    # would promote with the old. Here the "upgrade" touches the job kind's own module (a
    # copy, so the checkout is left alone).
    plugins = tmp_path / "plugins"
    plugins.mkdir()
    kind_file = plugins / "jobkinds_testing.py"
    shutil.copy(HERE / "jobkinds_testing.py", kind_file)
    job_id = _enqueue(sessions, steps=20, step_seconds=0.05)
    worker = workers("w", path_first=plugins)
    _wait(lambda: _job(sessions, job_id).step >= 3, 30, "progress")
    later = kind_file.stat().st_mtime_ns + 5_000_000_000
    os.utime(kind_file, ns=(later, later))
    job = _wait_status(sessions, job_id, "succeeded", "failed")
    assert job.status == JobStatus.succeeded
    assert job.attempts == 1  # the hand-back used no attempt
    runs = _runs(tmp_path, job_id)
    # first run: counted to the end, not promoted; second, after the restart: resumed at the
    # end and promoted
    assert [(r["attempt"], r["start"]) for r in runs if "start" in r] == [(1, 0), (1, 20)]
    assert job.result["resumed_from"] == 20
    with sessions() as s:
        assert (
            len(s.scalars(select(AuditEntry).where(AuditEntry.action == "test.promote")).all()) == 1
        )
    assert worker.poll() is None  # the same process, restarted in place (same PID)
    log = (tmp_path / "worker-w-0.log").read_text()
    assert "code on disk changed while it ran; handing it back unpromoted" in log
    assert log.count("started (database") == 2


def test_code_stamp_follows_python_files_only(tmp_path: Path) -> None:
    from backend.jobs.code_stamp import code_stamp

    (tmp_path / "pkg").mkdir()
    module = tmp_path / "pkg" / "a.py"
    module.write_text("x = 1\n")
    (tmp_path / "README.md").write_text("docs")
    first = code_stamp([tmp_path])
    assert code_stamp([tmp_path]) == first
    (tmp_path / "README.md").write_text("other docs")
    assert code_stamp([tmp_path]) == first
    module.write_text("x = 22\n")
    edited = code_stamp([tmp_path])
    assert edited != first
    (tmp_path / "pkg" / "b.py").write_text("")
    assert code_stamp([tmp_path]) != edited
    assert code_stamp([module]) != code_stamp([tmp_path])  # a file root is that file alone


def test_code_watch_rechecks_at_most_every_interval_and_stays_changed(tmp_path: Path) -> None:
    from backend.jobs.code_stamp import CodeWatch, package_roots

    module = tmp_path / "a.py"
    module.write_text("x = 1\n")
    watch = CodeWatch([tmp_path], min_interval_s=3600)
    eager = CodeWatch([tmp_path])
    module.write_text("x = 22\n")
    assert not watch.changed()  # not looked again within the hour
    assert eager.changed()
    module.write_text("x = 1\n")  # same size; the modification time still differs
    assert eager.changed()  # once changed, changed until restart
    # Extra job kind modules are found without importing them; unknown ones are left out.
    roots = package_roots(["tests.backend.jobkinds_testing", "no_such_module.kinds"])
    assert [r.name for r in roots] == ["backend", "models", "sim", "jobkinds_testing.py"]


def test_multi_gpu_worker_launches_training_under_torchrun() -> None:
    lease = queue.Lease(
        job_id=7, kind="train_dynamics", config={}, attempt=2, token="t", worker_id="w"
    )
    job = ["-m", "backend.jobs.run", "7", "--attempt", "2"]
    assert build_command(lease, gpus=4, distributed=True, python="py") == [
        "py",
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nnodes=1",
        "--nproc-per-node=4",
        *job,
    ]
    assert build_command(lease, gpus=1, distributed=True, python="py") == ["py", *job]
    assert build_command(lease, gpus=8, distributed=False, python="py") == ["py", *job]


def test_a_second_stop_signal_during_the_first_never_deadlocks() -> None:
    # A signal handler runs between bytecodes of the main thread, so a second SIGTERM can
    # arrive while the first handler is inside Event.set, holding its lock. Simulate exactly
    # that: the event's set() runs the handler again while it holds the lock.
    import signal
    import threading

    from backend.worker import _stop_once

    class SignalledTwice(threading.Event):
        def set(self) -> None:
            with self._cond:
                handler(signal.SIGTERM, None)  # the second signal, inside the first set()
                self._flag = True
                self._cond.notify_all()

    stop = SignalledTwice()
    handler = _stop_once(stop)
    done = threading.Event()
    thread = threading.Thread(target=lambda: (handler(signal.SIGTERM, None), done.set()))
    thread.daemon = True
    thread.start()
    assert done.wait(5), "the second signal deadlocked the handler"
    assert stop.is_set()
