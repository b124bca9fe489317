"""The job queue on real SQLite and real PostgreSQL: claims, leases, fencing, cancel, retry."""

from __future__ import annotations

import threading
import time
from collections import Counter

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from backend.core.db import transaction
from backend.jobs import queue
from backend.jobs.errors import JobStateConflict, LeaseLost
from backend.tables import Job, JobLog, JobMetric, JobStatus


def _enqueue(sessions: sessionmaker[Session], n: int = 1, **kwargs) -> list[int]:
    with transaction(sessions) as s:
        return [queue.enqueue(s, kind="k", config={"i": i}, **kwargs).id for i in range(n)]


def _claim(sessions: sessionmaker[Session], worker: str = "w1", lease: float = 30.0):
    with transaction(sessions) as s:
        return queue.claim(s, worker_id=worker, lease_seconds=lease)


def _job(sessions: sessionmaker[Session], job_id: int) -> Job:
    with sessions() as s:
        return s.get(Job, job_id)


def test_claim_order_and_empty_queue(sessions: sessionmaker[Session]) -> None:
    low = _enqueue(sessions, 2)
    (high,) = _enqueue(sessions, 1, priority=5)
    claimed = [_claim(sessions).job_id for _ in range(3)]
    assert claimed == [high, *low]
    assert _claim(sessions) is None
    job = _job(sessions, high)
    assert job.status == JobStatus.running and job.attempts == 1 and job.worker_id == "w1"
    assert job.lease_token and job.lease_expires_at and job.started_at


def test_kind_filter(sessions: sessionmaker[Session]) -> None:
    with transaction(sessions) as s:
        queue.enqueue(s, kind="a", config={})
        b = queue.enqueue(s, kind="b", config={}).id
    with transaction(sessions) as s:
        lease = queue.claim(s, worker_id="w", lease_seconds=30, kinds=["b"])
    assert lease.job_id == b and lease.kind == "b"
    with transaction(sessions) as s:
        assert queue.claim(s, worker_id="w", lease_seconds=30, kinds=["b", "c"]) is None


def test_heartbeat_writes_progress_and_renews(sessions: sessionmaker[Session]) -> None:
    (job_id,) = _enqueue(sessions)
    lease = _claim(sessions, lease=0.5)
    before = _job(sessions, job_id).lease_expires_at
    with transaction(sessions) as s:
        status = queue.heartbeat(
            s,
            lease,
            lease_seconds=30,
            step=3,
            total_steps=10,
            metrics={"losses/train": 0.5},
            metric_rows=[(2, {"losses/train": 0.7}), (3, {"losses/train": 0.5})],
            log_text="line 1\nline 2",
        )
    assert status == JobStatus.running
    job = _job(sessions, job_id)
    assert (job.step, job.total_steps, job.metrics) == (3, 10, {"losses/train": 0.5})
    assert job.lease_expires_at > before
    with sessions() as s:
        assert s.scalar(select(func.count()).select_from(JobMetric)) == 2
        assert s.scalar(select(JobLog.text)) == "line 1\nline 2"


def test_expired_lease_is_reclaimed_and_the_old_holder_is_fenced(
    sessions: sessionmaker[Session],
) -> None:
    (job_id,) = _enqueue(sessions)
    old = _claim(sessions, "old", lease=0.2)
    assert _claim(sessions, "other") is None  # the lease still holds
    time.sleep(0.35)
    new = _claim(sessions, "new")
    assert new.job_id == job_id and new.attempt == 2 and new.token != old.token
    # The old holder can write nothing any more: not progress, not results, not failure.
    with pytest.raises(LeaseLost), transaction(sessions) as s:
        queue.heartbeat(s, old, lease_seconds=30, step=99, log_text="zombie")
    with pytest.raises(LeaseLost), transaction(sessions) as s:
        queue.fence(s, old)
    with pytest.raises(LeaseLost), transaction(sessions) as s:
        queue.mark_failed(s, old, error="zombie", retry_delay_seconds=0)
    job = _job(sessions, job_id)
    assert job.status == JobStatus.running and job.worker_id == "new" and job.step == 0
    with sessions() as s:
        assert s.scalar(select(func.count()).select_from(JobLog)) == 0
    with transaction(sessions) as s:
        assert queue.fence(s, new) == JobStatus.running
        queue.mark_succeeded(s, new, result={"ok": True})
    job = _job(sessions, job_id)
    assert job.status == JobStatus.succeeded and job.result == {"ok": True}
    assert job.lease_token is None and job.finished_at is not None


def test_failed_attempts_requeue_then_fail(sessions: sessionmaker[Session]) -> None:
    (job_id,) = _enqueue(sessions, max_attempts=2)
    lease = _claim(sessions)
    with transaction(sessions) as s:
        assert queue.mark_failed(s, lease, error="boom", retry_delay_seconds=60) == "queued"
    job = _job(sessions, job_id)
    assert job.status == JobStatus.queued and job.error == "boom"
    assert _claim(sessions) is None  # waits out the retry delay
    with transaction(sessions) as s:
        s.get(Job, job_id).run_after = job.created_at
    lease = _claim(sessions)
    assert lease.attempt == 2
    with transaction(sessions) as s:
        assert queue.mark_failed(s, lease, error="boom 2", retry_delay_seconds=0) == "failed"
    job = _job(sessions, job_id)
    assert job.status == JobStatus.failed and job.error == "boom 2" and job.finished_at


def test_lost_worker_on_last_attempt_fails_the_job(sessions: sessionmaker[Session]) -> None:
    (job_id,) = _enqueue(sessions, max_attempts=1)
    _claim(sessions, lease=0.1)
    time.sleep(0.25)
    assert _claim(sessions) is None
    job = _job(sessions, job_id)
    assert job.status == JobStatus.failed and "lease expired" in job.error


def test_cancel(sessions: sessionmaker[Session]) -> None:
    queued, running = _enqueue(sessions, 2)
    with transaction(sessions) as s:
        s.get(Job, queued).priority = -1  # so that `running` is claimed
    lease = _claim(sessions)
    assert lease.job_id == running
    with transaction(sessions) as s:
        assert queue.cancel(s, queued).status == JobStatus.cancelled
        assert queue.cancel(s, running).status == JobStatus.cancelling
        assert queue.cancel(s, running).status == JobStatus.cancelling  # idempotent
    with transaction(sessions) as s:
        assert queue.heartbeat(s, lease, lease_seconds=30) == JobStatus.cancelling
    with pytest.raises(JobStateConflict), transaction(sessions) as s:
        queue.cancel(s, queued)
    with transaction(sessions) as s:
        queue.fence(s, lease)
        queue.mark_cancelled(s, lease)
    assert _job(sessions, running).status == JobStatus.cancelled
    assert _claim(sessions) is None


def test_cancelling_job_whose_worker_died_becomes_cancelled(
    sessions: sessionmaker[Session],
) -> None:
    (job_id,) = _enqueue(sessions)
    _claim(sessions, lease=0.1)
    with transaction(sessions) as s:
        queue.cancel(s, job_id)
    time.sleep(0.25)
    assert _claim(sessions) is None
    assert _job(sessions, job_id).status == JobStatus.cancelled


def test_retry_and_release(sessions: sessionmaker[Session]) -> None:
    (job_id,) = _enqueue(sessions, max_attempts=1)
    lease = _claim(sessions)
    with pytest.raises(JobStateConflict), transaction(sessions) as s:
        queue.retry(s, job_id, extra_attempts=2)
    with transaction(sessions) as s:
        queue.mark_failed(s, lease, error="x", retry_delay_seconds=0)
    with transaction(sessions) as s:
        job = queue.retry(s, job_id, extra_attempts=2)
        assert (job.status, job.attempts, job.max_attempts, job.error) == ("queued", 1, 3, None)
    lease = _claim(sessions)
    assert lease.attempt == 2
    with transaction(sessions) as s:
        queue.release(s, lease)  # a worker shutting down does not use up the attempt
    job = _job(sessions, job_id)
    assert (job.status, job.attempts) == (JobStatus.queued, 1)
    assert _claim(sessions).attempt == 2


def test_racing_claims_never_share_a_job(sessions: sessionmaker[Session]) -> None:
    n_jobs, n_threads = 60, 6
    _enqueue(sessions, n_jobs)
    claimed: list[tuple[str, int]] = []
    lock = threading.Lock()
    errors: list[BaseException] = []

    def work(name: str) -> None:
        try:
            while True:
                lease = _claim(sessions, name)
                if lease is None:
                    return
                with lock:
                    claimed.append((name, lease.job_id))
                with transaction(sessions) as s:
                    queue.fence(s, lease)
                    queue.mark_succeeded(s, lease, result={"by": name})
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(f"w{i}",)) for i in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    counts = Counter(job_id for _, job_id in claimed)
    assert len(counts) == n_jobs and set(counts.values()) == {1}
    with sessions() as s:
        jobs = s.scalars(select(Job)).all()
    assert {j.status for j in jobs} == {JobStatus.succeeded}
    assert {j.attempts for j in jobs} == {1}
