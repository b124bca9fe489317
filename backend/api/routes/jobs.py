"""Jobs: launch (validated against the kind's config schema), list, inspect, cancel, retry."""

from __future__ import annotations

import shutil
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path, Query, status
from pydantic import Field, StrictBool
from sqlalchemy import select

from backend.api.deps import (
    Pagination,
    Principal,
    SessionDep,
    SettingsDep,
    get_or_404,
    paginate,
    require,
)
from backend.api.schemas import MAX_ID, Body, Out, Page, UtcDatetime
from backend.core.config import Settings
from backend.core.errors import ApiError, Conflict, Forbidden, NotFound
from backend.core.permissions import Permission
from backend.jobs import queue
from backend.jobs.context import job_dir
from backend.jobs.errors import InvalidJobConfig, JobNotFound, JobStateConflict, UnknownJobKind
from backend.jobs.kinds import get_kind, load_kinds
from backend.store.audit import audit
from backend.tables import Job, JobLog, JobMetric, JobStatus, Role

router = APIRouter(prefix="/jobs", tags=["jobs"])

ReadJobs = Annotated[Principal, Depends(require(Permission.jobs_read))]
LaunchJobs = Annotated[Principal, Depends(require(Permission.jobs_launch))]

JobId = Annotated[int, Path(ge=1, le=MAX_ID, description="The job's id.")]
MAX_LOG_LINES = 5000
MAX_METRIC_POINTS = 10_000


def _kinds(settings: Settings) -> dict:
    return load_kinds(settings.extra_job_kinds)


class KindOut(Out):
    """A job kind: its config schema (JSON Schema) and every preset, fully resolved."""

    kind: str
    title: str
    distributed: bool = Field(description="Runs under torchrun on a worker with 2+ GPUs.")
    default_preset: str
    schema_: dict[str, Any] = Field(alias="schema", serialization_alias="schema")
    presets: dict[str, dict[str, Any]]


class JobCreate(Body):
    """A job to launch: its kind and a config for it (a preset plus overrides)."""

    kind: str = Field(max_length=64, description="One of GET /api/v1/jobs/kinds.")
    config: dict[str, Any] = Field(
        default_factory=dict,
        description='The kind\'s config: {"preset": "tiny"|"small"|"paper", ...overrides}. '
        "Unknown fields are rejected; the job stores the resolved config.",
    )
    priority: int = Field(0, ge=-100, le=100, description="Higher runs first.")
    max_attempts: int | None = Field(
        None, ge=1, le=20, description="Attempts before the job fails (default: the setting)."
    )


class JobRetry(Body):
    """How to retry a failed or cancelled job."""

    from_scratch: StrictBool = Field(  # it deletes things: "yes" or 1 is not a yes
        False,
        description="Delete the job's working folder (checkpoints included) first; by default "
        "the job resumes from its last checkpoint.",
    )


class PartProgress(Out):
    """Where a job whose steps run in equal parts, one after another, is in them."""

    name: str = Field(description="What a part is: 'member' for train_reward's ensemble.")
    index: int = Field(description="The part running now, from 1.")
    count: int = Field(description="How many parts.")
    step: int = Field(description="Steps done in this part.")
    total_steps: int = Field(description="Steps per part.")


class Progress(Out):
    """How far the job got."""

    step: int
    total_steps: int | None
    fraction: float | None
    part: PartProgress | None = Field(
        None,
        description="For a job whose steps run in several parts (train_reward's members): "
        "step and total_steps count across them, this says where it is in them.",
    )


class JobOut(Out):
    """A job as listed."""

    id: int
    kind: str
    status: JobStatus
    priority: int
    created_by: int | None
    created_at: UtcDatetime
    updated_at: UtcDatetime
    started_at: UtcDatetime | None
    finished_at: UtcDatetime | None
    attempts: int
    max_attempts: int
    worker_id: str | None
    progress: Progress
    error: str | None


class MetricPoint(Out):
    """The metrics a job reported at one step."""

    step: int
    attempt: int
    at: UtcDatetime
    metrics: dict[str, Any]


class JobDetail(JobOut):
    """A job with its config, latest metrics, metrics history, result and log tail."""

    config: dict[str, Any]
    heartbeat_at: UtcDatetime | None
    lease_expires_at: UtcDatetime | None
    metrics: dict[str, Any]
    result: dict[str, Any]
    metrics_history: list[MetricPoint]
    logs_tail: list[str]


class LogChunk(Out):
    """Output lines of one attempt, as the worker flushed them."""

    id: int
    attempt: int
    at: UtcDatetime
    text: str


def _progress(job: Job) -> Progress:
    fraction = None
    if job.total_steps:
        fraction = max(0.0, min(1.0, job.step / job.total_steps))
    progress = Progress(step=job.step, total_steps=job.total_steps, fraction=fraction)
    kind = load_kinds().get(job.kind)  # idempotent; the list may be read before any launch
    parts = kind.parts(job.config or {}) if kind is not None else None
    if parts and job.total_steps and job.total_steps % parts[1] == 0:
        per = job.total_steps // parts[1]
        index = min(parts[1], max(0, job.step - 1) // per + 1)
        progress.part = PartProgress(
            name=parts[0],
            index=index,
            count=parts[1],
            step=job.step - (index - 1) * per,
            total_steps=per,
        )
    return progress


def _summary(job: Job) -> JobOut:
    return JobOut(
        id=job.id,
        kind=job.kind,
        status=job.status,
        priority=job.priority,
        created_by=job.created_by,
        created_at=job.created_at,
        updated_at=job.updated_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        attempts=job.attempts,
        max_attempts=job.max_attempts,
        worker_id=job.worker_id,
        progress=_progress(job),
        error=job.error,
    )


def _history(session: SessionDep, job_id: int, limit: int) -> list[MetricPoint]:
    # A resumed attempt repeats the steps after its checkpoint; the latest attempt wins so
    # the curve is continuous. Newest rows first, so the cap keeps the end of the curve.
    rows = session.scalars(
        select(JobMetric)
        .where(JobMetric.job_id == job_id)
        .order_by(JobMetric.id.desc())
        .limit(limit * 2)
    ).all()
    by_step: dict[int, JobMetric] = {}
    for row in reversed(rows):
        by_step[row.step] = row
    points = [by_step[s] for s in sorted(by_step)][-limit:]
    return [MetricPoint.model_validate(p) for p in points]


def _log_tail(session: SessionDep, job_id: int, lines: int) -> list[str]:
    out: list[str] = []
    if lines == 0:
        return out
    chunks = session.scalars(
        select(JobLog.text).where(JobLog.job_id == job_id).order_by(JobLog.id.desc()).limit(lines)
    )
    for text in chunks:
        out[:0] = text.split("\n")
        if len(out) >= lines:
            break
    return out[-lines:]


def _detail(session: SessionDep, job: Job, *, log_lines: int, metric_points: int) -> JobDetail:
    return JobDetail(
        **_summary(job).model_dump(),
        config=job.config,
        heartbeat_at=job.heartbeat_at,
        lease_expires_at=job.lease_expires_at,
        metrics=job.metrics or {},
        result=job.result or {},
        metrics_history=_history(session, job.id, metric_points),
        logs_tail=_log_tail(session, job.id, log_lines),
    )


def _get(session: SessionDep, job_id: int) -> Job:
    job = get_or_404(session, Job, job_id, "job")
    return job


def _may_change(who: Principal, job: Job) -> None:
    if job.created_by == who.user_id or who.role in (Role.operator, Role.admin):
        return
    raise Forbidden(
        f"Job {job.id} was launched by someone else; only they, operators and admins may "
        "cancel or retry it."
    )


LogLines = Annotated[int, Query(ge=0, le=MAX_LOG_LINES, description="Log lines to include.")]
MetricPoints = Annotated[
    int, Query(ge=0, le=MAX_METRIC_POINTS, description="Metric points to include (the latest).")
]


@router.get("/kinds", response_model=list[KindOut], response_model_by_alias=True)
def list_kinds(settings: SettingsDep, who: ReadJobs) -> list[dict[str, Any]]:
    """List the job kinds with their config schemas and presets (for launch forms)."""
    return [kind.describe() for _, kind in sorted(_kinds(settings).items())]


@router.post("", response_model=JobDetail, status_code=status.HTTP_201_CREATED)
def launch_job(
    body: JobCreate, session: SessionDep, settings: SettingsDep, who: LaunchJobs
) -> JobDetail:
    """Launch a job: validate its config against the kind's schema and queue it."""
    _kinds(settings)
    try:
        kind = get_kind(body.kind)
        config = kind.resolve(body.config)
        kind.check_references(session, config)
    except UnknownJobKind as exc:
        raise ApiError(
            str(exc),
            status=422,
            code="validation_error",
            details=[{"loc": ["body", "kind"], "msg": str(exc), "type": "unknown_job_kind"}],
        ) from exc
    except InvalidJobConfig as exc:
        details = [{**e, "loc": ["body", *e.get("loc", [])]} for e in exc.errors]
        raise ApiError(str(exc), status=422, code="validation_error", details=details) from exc
    resolved = config.model_dump(mode="json")
    job = queue.enqueue(
        session,
        kind=kind.name,
        config=resolved,
        created_by=who.user_id,
        priority=body.priority,
        max_attempts=body.max_attempts or settings.job_max_attempts,
    )
    audit(
        session,
        actor_id=who.user_id,
        action="job.create",
        target=f"job:{job.id}",
        details={"kind": kind.name, "preset": config.preset, "priority": body.priority},
    )
    session.commit()
    return _detail(session, job, log_lines=0, metric_points=0)


@router.get("", response_model=Page[JobOut])
def list_jobs(
    session: SessionDep,
    page: Pagination,
    who: ReadJobs,
    status_: Annotated[
        list[JobStatus] | None, Query(alias="status", max_length=6, description="Statuses.")
    ] = None,
    kind: Annotated[list[str] | None, Query(max_length=20, description="Kinds.")] = None,
    created_by: Annotated[
        int | None, Query(ge=1, le=MAX_ID, description="Launched by this user.")
    ] = None,
) -> Page[JobOut]:
    """List jobs, newest first, filtered by status, kind and who launched them."""
    query = select(Job)
    if status_:
        query = query.where(Job.status.in_(status_))
    if kind:
        query = query.where(Job.kind.in_(kind))
    if created_by is not None:
        query = query.where(Job.created_by == created_by)
    return Page(**paginate(session, query.order_by(Job.id.desc()), page, _summary))


@router.get("/{job_id}", response_model=JobDetail)
def get_job(
    job_id: JobId,
    session: SessionDep,
    who: ReadJobs,
    log_lines: LogLines = 200,
    metric_points: MetricPoints = 1000,
) -> JobDetail:
    """Show a job: status, progress, latest metrics, metrics history, result, log tail."""
    return _detail(session, _get(session, job_id), log_lines=log_lines, metric_points=metric_points)


@router.get("/{job_id}/logs", response_model=list[LogChunk])
def get_job_logs(
    job_id: JobId,
    session: SessionDep,
    who: ReadJobs,
    after: Annotated[int, Query(ge=0, le=MAX_ID, description="Only chunks with a larger id.")] = 0,
    limit: Annotated[int, Query(ge=1, le=500, description="Chunks per call.")] = 100,
) -> list[LogChunk]:
    """Read a job's output incrementally: pass the last chunk id you have as ``after``."""
    _get(session, job_id)
    rows = session.scalars(
        select(JobLog)
        .where(JobLog.job_id == job_id, JobLog.id > after)
        .order_by(JobLog.id)
        .limit(limit)
    )
    return [LogChunk.model_validate(r) for r in rows]


@router.post("/{job_id}/cancel", response_model=JobDetail)
def cancel_job(job_id: JobId, session: SessionDep, who: LaunchJobs) -> JobDetail:
    """Cancel a job: a queued one at once; a running one is stopped by its worker."""
    _may_change(who, _get(session, job_id))
    try:
        job = queue.cancel(session, job_id)
    except JobNotFound as exc:
        raise NotFound(str(exc)) from exc
    except JobStateConflict as exc:
        raise Conflict(str(exc), code="job_finished") from exc
    audit(
        session,
        actor_id=who.user_id,
        action="job.cancel",
        target=f"job:{job_id}",
        details={"status": job.status.value},
    )
    session.commit()
    return _detail(session, job, log_lines=0, metric_points=0)


@router.post("/{job_id}/retry", response_model=JobDetail)
def retry_job(
    job_id: JobId,
    session: SessionDep,
    settings: SettingsDep,
    who: LaunchJobs,
    body: JobRetry | None = None,
) -> JobDetail:
    """Queue a failed or cancelled job again (it resumes from its last checkpoint)."""
    body = body or JobRetry()
    _may_change(who, _get(session, job_id))
    try:
        job = queue.retry(session, job_id, extra_attempts=settings.job_max_attempts)
    except JobNotFound as exc:
        raise NotFound(str(exc)) from exc
    except JobStateConflict as exc:
        raise Conflict(str(exc), code="job_not_retryable") from exc
    if body.from_scratch:
        # Safe: the job is failed or cancelled, so no worker holds it while we delete.
        shutil.rmtree(job_dir(settings, job_id), ignore_errors=True)
    audit(
        session,
        actor_id=who.user_id,
        action="job.retry",
        target=f"job:{job_id}",
        details={"from_scratch": body.from_scratch, "max_attempts": job.max_attempts},
    )
    session.commit()
    return _detail(session, job, log_lines=0, metric_points=0)
