"""The job queue: a table with a status enum, a lease and a heartbeat (after Procrastinate).

Every function takes an open session and does its work inside the caller's transaction
(``backend.core.db.transaction``); nothing here commits.

Claims. On PostgreSQL a worker claims the first runnable job with ``SELECT ... FOR UPDATE
SKIP LOCKED`` inside one ``UPDATE ... RETURNING``, so workers racing for jobs each get a
different one without waiting on each other. SQLite has no ``SKIP LOCKED``; there the same
``UPDATE jobs ... WHERE id = (SELECT id ... LIMIT 1) RETURNING`` is atomic because SQLite has
one writer at a time and our engine begins every transaction with ``BEGIN IMMEDIATE``.

Leases and fencing. A claim sets ``lease_token`` to a fresh random value and
``lease_expires_at`` to now + the lease; the worker renews it with every heartbeat. A job
whose lease expired is claimable again (that is how a job survives its worker's death), and
the new claim changes the token. Every later write of a worker is conditional on its token
(``fence``), so a worker that lost its lease cannot change the job any more; it notices at its
next heartbeat (``LeaseLost``) and stops its subprocess. Workers also stop their subprocess on
their own when they could not renew in time (``backend.jobs.runner``), so two attempts of one
job never run at once.

Time. On PostgreSQL "now" is the database's clock, so workers on machines whose clocks
disagree still agree about leases. SQLite is embedded (one machine), so Python's clock is it.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import (
    ColumnElement,
    Interval,
    and_,
    func,
    literal,
    or_,
    select,
    update,
)
from sqlalchemy.orm import Session

from backend.jobs.errors import JobNotFound, JobStateConflict, LeaseLost
from backend.tables import TERMINAL_JOB_STATUSES, Job, JobLog, JobMetric, JobStatus, UtcDateTime


@dataclass(frozen=True)
class Lease:
    """A worker's claim on one attempt of one job."""

    job_id: int
    kind: str
    config: dict[str, Any]
    attempt: int
    token: str
    worker_id: str


def _is_postgres(session: Session) -> bool:
    return session.get_bind().dialect.name == "postgresql"


def db_now(session: Session) -> ColumnElement[datetime]:
    """SQL expression for "now" on the clock every worker agrees on (see module docstring)."""
    if _is_postgres(session):
        return func.now()
    return literal(datetime.now(UTC), UtcDateTime())


def db_later(session: Session, seconds: float) -> ColumnElement[datetime]:
    """SQL expression for now + ``seconds``."""
    if _is_postgres(session):
        return func.now() + literal(timedelta(seconds=seconds), Interval())
    return literal(datetime.now(UTC) + timedelta(seconds=seconds), UtcDateTime())


def enqueue(
    session: Session,
    *,
    kind: str,
    config: dict[str, Any],
    created_by: int | None = None,
    priority: int = 0,
    max_attempts: int = 3,
) -> Job:
    """Add a queued job (the config must already be validated against the kind's schema)."""
    job = Job(
        kind=kind,
        config=config,
        created_by=created_by,
        priority=priority,
        max_attempts=max_attempts,
        status=JobStatus.queued,
    )
    session.add(job)
    session.flush()
    return job


def reap(session: Session) -> int:
    """Settle jobs whose worker vanished and that must not run again; returns how many.

    A ``cancelling`` job whose lease expired becomes ``cancelled`` (its worker died before it
    could confirm). A ``running`` job whose lease expired on its last allowed attempt becomes
    ``failed``. Other expired ``running`` jobs are left for :func:`claim`, which resumes them.
    """
    now = db_now(session)
    expired = and_(Job.lease_expires_at.is_not(None), Job.lease_expires_at < now)
    cleared = {"lease_token": None, "lease_expires_at": None, "finished_at": now, "updated_at": now}
    n = session.execute(
        update(Job)
        .where(Job.status == JobStatus.cancelling, expired)
        .values(status=JobStatus.cancelled, **cleared)
        .execution_options(synchronize_session=False)
    ).rowcount
    n += session.execute(
        update(Job)
        .where(Job.status == JobStatus.running, expired, Job.attempts >= Job.max_attempts)
        .values(
            status=JobStatus.failed,
            error="The worker running the last allowed attempt stopped responding (its lease "
            "expired); retry the job to give it more attempts.",
            **cleared,
        )
        .execution_options(synchronize_session=False)
    ).rowcount
    return n


def claim(
    session: Session,
    *,
    worker_id: str,
    lease_seconds: float,
    kinds: list[str] | None = None,
) -> Lease | None:
    """Claim the next runnable job for ``worker_id``, or None when there is none.

    Runnable: ``queued`` and due, or ``running`` with an expired lease (its worker died; this
    claim resumes it from its checkpoint). Highest priority first, then oldest.
    """
    reap(session)
    now = db_now(session)
    runnable = or_(
        and_(Job.status == JobStatus.queued, Job.run_after <= now),
        and_(
            Job.status == JobStatus.running,
            Job.lease_expires_at < now,
            Job.attempts < Job.max_attempts,
        ),
    )
    candidate = select(Job.id).where(runnable)
    if kinds:
        candidate = candidate.where(Job.kind.in_(kinds))
    candidate = candidate.order_by(Job.priority.desc(), Job.id).limit(1)
    if _is_postgres(session):
        candidate = candidate.with_for_update(skip_locked=True)
    token = secrets.token_hex(16)
    row = session.execute(
        update(Job)
        .where(Job.id == candidate.scalar_subquery())
        .values(
            status=JobStatus.running,
            attempts=Job.attempts + 1,
            worker_id=worker_id,
            lease_token=token,
            lease_expires_at=db_later(session, lease_seconds),
            heartbeat_at=now,
            started_at=func.coalesce(Job.started_at, now),
            updated_at=now,
        )
        .returning(Job.id, Job.kind, Job.config, Job.attempts)
        .execution_options(synchronize_session=False)
    ).first()
    if row is None:
        return None
    return Lease(
        job_id=row.id,
        kind=row.kind,
        config=dict(row.config or {}),
        attempt=row.attempts,
        token=token,
        worker_id=worker_id,
    )


def fence(session: Session, lease: Lease) -> JobStatus:
    """Lock the job and check that ``lease`` still holds it; returns its status.

    Raises ``LeaseLost`` when the lease expired and another worker claimed the job, or when
    the job was settled without this worker. Call it first in every transaction that a
    worker uses to write results.
    """
    query = select(Job.status).where(
        Job.id == lease.job_id,
        Job.lease_token == lease.token,
        Job.status.in_([JobStatus.running, JobStatus.cancelling]),
    )
    if _is_postgres(session):
        query = query.with_for_update()
    status = session.scalar(query)
    if status is None:
        raise LeaseLost()
    return JobStatus(status)


def heartbeat(
    session: Session,
    lease: Lease,
    *,
    lease_seconds: float,
    step: int | None = None,
    total_steps: int | None = None,
    metrics: dict[str, Any] | None = None,
    metric_rows: list[tuple[int, dict[str, Any]]] = (),  # type: ignore[assignment]
    log_text: str = "",
) -> JobStatus:
    """Renew the lease and write progress; returns the status (``cancelling`` = stop now).

    Raises ``LeaseLost`` (and writes nothing) when the lease is no longer this worker's.
    """
    now = db_now(session)
    values: dict[str, Any] = {
        "heartbeat_at": now,
        "lease_expires_at": db_later(session, lease_seconds),
        "updated_at": now,
    }
    if step is not None:
        values["step"] = step
    if total_steps is not None:
        values["total_steps"] = total_steps
    if metrics is not None:
        values["metrics"] = metrics
    status = session.execute(
        update(Job)
        .where(
            Job.id == lease.job_id,
            Job.lease_token == lease.token,
            Job.status.in_([JobStatus.running, JobStatus.cancelling]),
        )
        .values(**values)
        .returning(Job.status)
        .execution_options(synchronize_session=False)
    ).scalar()
    if status is None:
        raise LeaseLost()
    for metric_step, metric_values in metric_rows:
        session.add(
            JobMetric(
                job_id=lease.job_id, attempt=lease.attempt, step=metric_step, metrics=metric_values
            )
        )
    if log_text:
        session.add(JobLog(job_id=lease.job_id, attempt=lease.attempt, text=log_text))
    return JobStatus(status)


def _settle(session: Session, lease: Lease, status: JobStatus, **values: Any) -> None:
    now = db_now(session)
    session.execute(
        update(Job)
        .where(Job.id == lease.job_id, Job.lease_token == lease.token)
        .values(
            status=status,
            lease_token=None,
            lease_expires_at=None,
            updated_at=now,
            **values,
        )
        .execution_options(synchronize_session=False)
    )


def mark_succeeded(session: Session, lease: Lease, *, result: dict[str, Any]) -> None:
    """Settle the job as succeeded (call after ``fence`` returned ``running`` and after the
    outputs were promoted in the same transaction)."""
    _settle(
        session,
        lease,
        JobStatus.succeeded,
        result=result,
        error=None,
        finished_at=db_now(session),
    )


def mark_cancelled(session: Session, lease: Lease) -> None:
    """Settle the job as cancelled (its subprocess was stopped; nothing was promoted)."""
    _settle(session, lease, JobStatus.cancelled, finished_at=db_now(session))


def mark_failed(
    session: Session, lease: Lease, *, error: str, retry_delay_seconds: float
) -> JobStatus:
    """End this attempt with an error: queue it again if attempts are left, else fail it.

    The delay before the next attempt doubles with every attempt. Returns the new status.
    """
    status = fence(session, lease)
    if status == JobStatus.cancelling:
        mark_cancelled(session, lease)
        return JobStatus.cancelled
    max_attempts = session.scalar(select(Job.max_attempts).where(Job.id == lease.job_id)) or 0
    if lease.attempt < max_attempts:
        delay = retry_delay_seconds * 2 ** (lease.attempt - 1)
        _settle(session, lease, JobStatus.queued, error=error, run_after=db_later(session, delay))
        return JobStatus.queued
    _settle(session, lease, JobStatus.failed, error=error, finished_at=db_now(session))
    return JobStatus.failed


def release(session: Session, lease: Lease) -> None:
    """Give the job back without using up the attempt (the worker is shutting down)."""
    status = fence(session, lease)
    if status == JobStatus.cancelling:
        mark_cancelled(session, lease)
        return
    _settle(session, lease, JobStatus.queued, attempts=Job.attempts - 1, run_after=db_now(session))


def _locked_job(session: Session, job_id: int) -> Job:
    query = select(Job).where(Job.id == job_id)
    if _is_postgres(session):
        query = query.with_for_update()
    job = session.scalar(query)
    if job is None:
        raise JobNotFound(f"No job {job_id}.")
    return job


def cancel(session: Session, job_id: int) -> Job:
    """Cancel a job: a queued one at once, a running one through its worker (``cancelling``).

    Cancelling a job that is already cancelling changes nothing; a finished job raises
    ``JobStateConflict``.
    """
    job = _locked_job(session, job_id)
    if job.status == JobStatus.queued:
        job.status = JobStatus.cancelled
        job.finished_at = job.updated_at = datetime.now(UTC)
    elif job.status == JobStatus.running:
        job.status = JobStatus.cancelling
        job.updated_at = datetime.now(UTC)
    elif job.status in TERMINAL_JOB_STATUSES:
        raise JobStateConflict(
            f"Job {job_id} has status {job.status.value}; only a queued or running job can be "
            "cancelled."
        )
    session.flush()
    return job


def retry(session: Session, job_id: int, *, extra_attempts: int) -> Job:
    """Queue a failed or cancelled job again with ``extra_attempts`` more attempts.

    The job keeps its id and working folder, so a training job resumes from its last
    checkpoint (delete the folder first to start over; see ``backend.jobs.runner``).
    """
    job = _locked_job(session, job_id)
    if job.status not in (JobStatus.failed, JobStatus.cancelled):
        raise JobStateConflict(
            f"Job {job_id} has status {job.status.value}; only a failed or cancelled job can be "
            "retried."
        )
    now = datetime.now(UTC)
    job.status = JobStatus.queued
    job.max_attempts = job.attempts + extra_attempts
    job.run_after = now
    job.updated_at = now
    job.finished_at = None
    job.error = None
    job.lease_token = None
    job.lease_expires_at = None
    session.flush()
    return job
