"""SQLAlchemy 2.0 typed tables: the service's metadata in SQL.

Large binary data (frames, checkpoints, clip media) lives in the artifact store; rows
here hold references (content hashes) to it. Change a table here, then regenerate the
migration (see ``migrations/README.md``); ``tests/test_migrations.py`` fails on drift.

Every moment in time is a :class:`UtcDateTime` column: written as UTC and read back as a
timezone-aware UTC datetime on both databases, so no code above compares a naive one.
"""

from __future__ import annotations

import enum
from datetime import UTC, datetime

from sqlalchemy import (
    JSON,
    BigInteger,
    CheckConstraint,
    DateTime,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    event,
    text,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, ORMExecuteState, Session, mapped_column

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    """Timezone-aware now in UTC (stored as UTC on both databases)."""
    return datetime.now(UTC)


def as_utc(value: datetime | None) -> datetime | None:
    """``value`` as a timezone-aware UTC datetime; a naive one is taken to be UTC already."""
    if value is None:
        return None
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class UtcDateTime(TypeDecorator[datetime]):
    """A moment in time: stored as UTC, always read back timezone-aware, in UTC.

    The column is ``TIMESTAMP WITH TIME ZONE`` on PostgreSQL, which answers in the session's
    time zone, and text without an offset on SQLite, which answers naive datetimes; this
    type makes both answer the same. Written values are converted to UTC first (SQLite
    would drop any other offset without converting); naive ones are taken to be UTC.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        """To the database: UTC."""
        return as_utc(value)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        """From the database: aware, UTC."""
        return as_utc(value)


class Base(DeclarativeBase):
    """Declarative base with constraint names that are stable across databases."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UtcDateTime, dict: JSON, list: JSON}


class Role(enum.StrEnum):
    """What a user may do; the permission table in ``backend.core.permissions`` maps roles."""

    contractor = "contractor"  # records demonstrations, sketches clips
    operator = "operator"  # runs the dashboard: datasets, jobs, rounds, evaluations, review
    researcher = "researcher"  # reads everything, launches jobs through the API
    admin = "admin"  # everything, plus users and tokens


class User(Base):
    """A person (or a service account) who signs in."""

    __tablename__ = "users"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    username: Mapped[str] = mapped_column(String(64), unique=True)
    password_hash: Mapped[str | None] = mapped_column(String(255))
    role: Mapped[Role] = mapped_column(Enum(Role, name="role", native_enum=False, length=16))
    is_active: Mapped[bool] = mapped_column(default=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class AuditEntry(Base):
    """Append-only log of every change: who, what, when, request id."""

    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    action: Mapped[str] = mapped_column(String(64))
    target: Mapped[str | None] = mapped_column(String(128))
    request_id: Mapped[str | None] = mapped_column(String(64))
    details: Mapped[dict] = mapped_column(default=dict)
    note: Mapped[str | None] = mapped_column(Text)


class ApiToken(Base):
    """A bearer token for the API: shown once, stored as a SHA-256 hash, scoped, revocable."""

    __tablename__ = "api_tokens"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(128), default="")
    prefix: Mapped[str] = mapped_column(String(16), index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    scopes: Mapped[list] = mapped_column(default=list)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime | None] = mapped_column()
    revoked_at: Mapped[datetime | None] = mapped_column()
    last_used_at: Mapped[datetime | None] = mapped_column()


class JobStatus(enum.StrEnum):
    """Where a job is in its life; the worker moves it along, people only cancel or retry."""

    queued = "queued"  # waiting for a worker (or for run_after, when an attempt failed)
    running = "running"  # a worker holds the lease and runs the subprocess
    cancelling = "cancelling"  # cancel asked while running; the lease holder stops it
    succeeded = "succeeded"  # finished; its outputs were promoted in the same transaction
    failed = "failed"  # gave up: an error (or a lost worker) on the last allowed attempt
    cancelled = "cancelled"  # stopped on request; outputs, if any, were not promoted


TERMINAL_JOB_STATUSES = frozenset({JobStatus.succeeded, JobStatus.failed, JobStatus.cancelled})


class Job(Base):
    """A training, synthesis or evaluation run, queued in SQL and leased by one worker.

    ``lease_token`` fences the lease holder: it is new on every claim, and every write a
    worker makes is conditional on it, so a worker whose lease expired and was taken by
    another can no longer change the job.
    """

    __tablename__ = "jobs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(64), index=True)
    config: Mapped[dict] = mapped_column(default=dict)
    status: Mapped[JobStatus] = mapped_column(
        Enum(JobStatus, name="job_status", native_enum=False, length=16),
        default=JobStatus.queued,
        index=True,
    )
    priority: Mapped[int] = mapped_column(Integer, default=0)
    created_by: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), index=True
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)
    run_after: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column()
    finished_at: Mapped[datetime | None] = mapped_column()
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    worker_id: Mapped[str | None] = mapped_column(String(128))
    lease_token: Mapped[str | None] = mapped_column(String(64))
    lease_expires_at: Mapped[datetime | None] = mapped_column()
    heartbeat_at: Mapped[datetime | None] = mapped_column()
    step: Mapped[int] = mapped_column(Integer, default=0)
    total_steps: Mapped[int | None] = mapped_column(Integer)
    metrics: Mapped[dict] = mapped_column(default=dict)
    result: Mapped[dict] = mapped_column(default=dict)
    error: Mapped[str | None] = mapped_column(Text)


class JobMetric(Base):
    """One progress report of a job: its step and the metrics at that step."""

    __tablename__ = "job_metrics"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    attempt: Mapped[int] = mapped_column(Integer)
    at: Mapped[datetime] = mapped_column(default=utcnow)
    step: Mapped[int] = mapped_column(Integer)
    metrics: Mapped[dict] = mapped_column(default=dict)


class JobLog(Base):
    """A chunk of a job's output (stdout and stderr), as the worker flushed it."""

    __tablename__ = "job_logs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    attempt: Mapped[int] = mapped_column(Integer)
    at: Mapped[datetime] = mapped_column(default=utcnow)
    text: Mapped[str] = mapped_column(Text)


# -- accounts: browser sessions and one-time login links ----------------------------------------


class BrowserSession(Base):
    """A signed-in browser: the cookie holds a random token, this row its SHA-256 hash.

    Server-side rows (not self-contained signed cookies) so that logout, deactivation and
    expiry take effect at once on every server.
    """

    __tablename__ = "browser_sessions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime] = mapped_column()
    revoked_at: Mapped[datetime | None] = mapped_column()
    ip: Mapped[str | None] = mapped_column(String(64))


class LoginLink(Base):
    """A one-time sign-in link (``/login?once=...``), e.g. for the first admin."""

    __tablename__ = "login_links"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime] = mapped_column()
    used_at: Mapped[datetime | None] = mapped_column()


class LoginAttempt(Base):
    """A sign-in attempt counted by the login rate limiter (``backend.core.security``).

    One row per attempt and key (``u:<username>`` or ``ip:<address>``); rows older than the
    window are deleted as new ones come, a success deletes its username's rows. In the
    database, so every server process of a deployment counts the same attempts.
    """

    __tablename__ = "login_attempts"
    __table_args__ = (Index("ix_login_attempts_key_at", "key", "at"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key: Mapped[str] = mapped_column(String(200))
    at: Mapped[datetime] = mapped_column(index=True)


# -- data: demonstrations, datasets, models, rounds, clips, sketches, evaluations ---------------


class Demonstration(Base):
    """One recorded episode: T actions, T+1 frames (in the artifact store), statistics.

    Immutable once stored. ``length`` is T; the frames artifact holds T+1 frames.
    """

    __tablename__ = "demonstrations"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    contractor_id: Mapped[int] = mapped_column(ForeignKey("users.id"), index=True)
    variant: Mapped[str] = mapped_column(String(64), index=True)
    seed: Mapped[int] = mapped_column(BigInteger)
    length: Mapped[int] = mapped_column(Integer)
    actions: Mapped[list] = mapped_column(deferred=True)  # T x 2 floats in [-1, 1]
    frames_artifact: Mapped[str] = mapped_column(String(64))  # npz, key "frames"
    infos_artifact: Mapped[str | None] = mapped_column(String(64))  # JSON list of T dicts
    apples: Mapped[int] = mapped_column(Integer, default=0)
    violations: Mapped[int] = mapped_column(Integer, default=0, index=True)
    noop_count: Mapped[int] = mapped_column(Integer, default=0)
    action_changes: Mapped[int] = mapped_column(Integer, default=0)
    distinct_actions: Mapped[int] = mapped_column(Integer, default=0)
    incomplete: Mapped[bool] = mapped_column(default=False)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)


class TeleopJournal(Base):
    """A teleop episode in progress, kept outside the host that records it
    (``backend.teleop.keeper``): what it takes to rebuild it if that host dies.

    The web process that relays the episode's frames writes its row every
    ``teleop_journal_seconds`` (``updated_at`` is its heartbeat) and deletes it once the arena
    has stored the episode. A row whose ``updated_at`` is older than
    ``teleop_journal_stale_seconds`` belongs to a server that stopped: any server rebuilds
    it with ``sim.replay``, stores it flagged incomplete, and keeps the row with its
    ``outcome`` until the contractor's next teleop session tells them (its ``hello``).
    """

    __tablename__ = "teleop_journals"

    episode_key: Mapped[str] = mapped_column(String(64), primary_key=True)  # server:sid:episode
    server_id: Mapped[str] = mapped_column(String(32), index=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    variant: Mapped[str] = mapped_column(String(64))
    episode: Mapped[int] = mapped_column(Integer)  # the session's episode number
    seed: Mapped[int] = mapped_column(BigInteger)
    controller_seed: Mapped[int] = mapped_column(BigInteger)
    steps: Mapped[int] = mapped_column(Integer)
    keys: Mapped[bytes] = mapped_column(LargeBinary)  # u8 per step: the keys applied
    seqs: Mapped[bytes] = mapped_column(LargeBinary)  # u32 LE per step: the input seq applied
    apples: Mapped[int] = mapped_column(Integer, default=0)
    violations: Mapped[int] = mapped_column(Integer, default=0)
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    outcome: Mapped[str | None] = mapped_column(String(16))  # None (in progress), stored, failed
    demonstration_id: Mapped[int | None] = mapped_column(
        ForeignKey("demonstrations.id", ondelete="SET NULL")
    )
    error: Mapped[str | None] = mapped_column(String(500))


class Dataset(Base):
    """A named, immutable selection of demonstrations with its train/test split."""

    __tablename__ = "datasets"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    description: Mapped[str] = mapped_column(Text, default="")
    filters: Mapped[dict] = mapped_column(default=dict)
    test_fraction: Mapped[float] = mapped_column(Float)
    split_seed: Mapped[int] = mapped_column(Integer)
    n_train: Mapped[int] = mapped_column(Integer)
    n_test: Mapped[int] = mapped_column(Integer)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class DatasetMember(Base):
    """One demonstration in a dataset, on the train or the test side."""

    __tablename__ = "dataset_members"

    dataset_id: Mapped[int] = mapped_column(
        ForeignKey("datasets.id", ondelete="CASCADE"), primary_key=True
    )
    demonstration_id: Mapped[int] = mapped_column(
        ForeignKey("demonstrations.id"), primary_key=True, index=True
    )
    split: Mapped[str] = mapped_column(String(8))  # "train" or "test"


class TrainedModel(Base):
    """A model in the registry: a checkpoint folder in the artifact store and where it came from."""

    __tablename__ = "models"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), default="")
    kind: Mapped[str] = mapped_column(String(32), index=True)  # dynamics, reward, ...
    preset: Mapped[str] = mapped_column(String(64), default="")
    checkpoint_artifact: Mapped[str] = mapped_column(String(64))  # a put_dir manifest
    config: Mapped[dict] = mapped_column(default=dict)
    metrics: Mapped[dict] = mapped_column(default=dict)
    source_dataset_id: Mapped[int | None] = mapped_column(ForeignKey("datasets.id"), index=True)
    source_sketches: Mapped[dict | None] = mapped_column()  # e.g. {"round_ids": [1, 2]}
    job_id: Mapped[int | None] = mapped_column(Integer, index=True)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class QueryRound(Base):
    """One round of reward queries: an objective, the models it used, the clips it asked for."""

    __tablename__ = "query_rounds"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    objective: Mapped[str] = mapped_column(String(32))
    model_ids: Mapped[list] = mapped_column(default=list)
    n_clips: Mapped[int] = mapped_column(Integer)
    notes: Mapped[str] = mapped_column(Text, default="")
    job_id: Mapped[int | None] = mapped_column(Integer, index=True)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


MAX_CLIP_FRAMES = 50


class Clip(Base):
    """A clip of up to 50 frames to sketch; frames in the artifact store. Immutable."""

    __tablename__ = "clips"
    __table_args__ = (CheckConstraint("length >= 1 AND length <= 50", name="length_range"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    round_id: Mapped[int | None] = mapped_column(ForeignKey("query_rounds.id"), index=True)
    frames_artifact: Mapped[str] = mapped_column(String(64))  # npz, key "frames"
    length: Mapped[int] = mapped_column(Integer)  # number of frames
    provenance: Mapped[dict] = mapped_column(default=dict)
    sketches_wanted: Mapped[int | None] = mapped_column(Integer)  # None: the setting
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class SketchAssignment(Base):
    """A lease on a clip for one contractor; at most one per (clip, contractor), ever, and at
    most one open (neither sketched nor released) per contractor at a time.

    The second rule is the database's, not only a check before the insert: concurrent
    requests of one contractor each saw no lease and took one each on PostgreSQL (issue 26).
    An expired lease is released (``released_at``) when its contractor takes the next one.
    """

    __tablename__ = "sketch_assignments"
    __table_args__ = (
        UniqueConstraint("clip_id", "contractor_id"),
        Index(
            "uq_sketch_assignments_open_per_contractor",
            "contractor_id",
            unique=True,
            sqlite_where=text("completed_at IS NULL AND released_at IS NULL"),
            postgresql_where=text("completed_at IS NULL AND released_at IS NULL"),
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    clip_id: Mapped[int] = mapped_column(ForeignKey("clips.id"), index=True)
    contractor_id: Mapped[int] = mapped_column(ForeignKey("users.id"), index=True)
    leased_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime] = mapped_column(index=True)
    completed_at: Mapped[datetime | None] = mapped_column()
    released_at: Mapped[datetime | None] = mapped_column()  # expired, replaced by the next


class DeploymentFact(Base):
    """A fact about the deployment this database belongs to (``backend.deployment``): the id
    and path of its artifact store."""

    __tablename__ = "deployment_facts"

    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(String(1000))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Sketch(Base):
    """A reward sketch: one value in [-1, 1] per clip frame. Immutable."""

    __tablename__ = "sketches"
    __table_args__ = (
        UniqueConstraint("contractor_id", "idempotency_key"),
        UniqueConstraint("clip_id", "contractor_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    clip_id: Mapped[int] = mapped_column(ForeignKey("clips.id"), index=True)
    contractor_id: Mapped[int] = mapped_column(ForeignKey("users.id"), index=True)
    assignment_id: Mapped[int | None] = mapped_column(ForeignKey("sketch_assignments.id"))
    values: Mapped[list] = mapped_column()
    time_spent_s: Mapped[float | None] = mapped_column(Float)
    idempotency_key: Mapped[str] = mapped_column(String(128))
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)


class Evaluation(Base):
    """The result of an evaluation job (an agent in the real arena, a model on a test set)."""

    __tablename__ = "evaluations"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(32), index=True)  # agent, dynamics, reward, ...
    model_id: Mapped[int | None] = mapped_column(ForeignKey("models.id"), index=True)
    policy: Mapped[str] = mapped_column(String(64), default="")  # mpc, random, ...
    variant: Mapped[str | None] = mapped_column(String(64))
    metrics: Mapped[dict] = mapped_column(default=dict)
    config: Mapped[dict] = mapped_column(default=dict)
    job_id: Mapped[int | None] = mapped_column(Integer, index=True)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


# -- guards: append-only and immutable rows -----------------------------------------------------

IMMUTABLE_TABLES: tuple[type[Base], ...] = (
    AuditEntry,
    Demonstration,
    Dataset,
    DatasetMember,
    Clip,
    Sketch,
)
"""Rows that are written once and never changed or deleted through the ORM."""


class ImmutableRowError(RuntimeError):
    """This row is append-only: it may be inserted, never updated or deleted."""


@event.listens_for(Session, "before_flush")
def _guard_immutable_rows(session: Session, flush_context, instances) -> None:  # noqa: ANN001
    for obj in session.dirty:
        if isinstance(obj, IMMUTABLE_TABLES) and session.is_modified(obj):
            raise ImmutableRowError(f"{type(obj).__name__} rows are append-only; not updated")
    for obj in session.deleted:
        if isinstance(obj, IMMUTABLE_TABLES):
            raise ImmutableRowError(f"{type(obj).__name__} rows are append-only; not deleted")
    # Audit entries written without a request id get the one of the request (set by the API
    # on ``session.info``), so every change made during a request carries its id.
    request_id = session.info.get("request_id")
    if request_id:
        for obj in session.new:
            if isinstance(obj, AuditEntry) and obj.request_id is None:
                obj.request_id = request_id


@event.listens_for(Session, "do_orm_execute")
def _guard_bulk_statements(state: ORMExecuteState) -> None:
    if not (state.is_update or state.is_delete):
        return
    mapper = state.bind_mapper
    if mapper is not None and mapper.class_ in IMMUTABLE_TABLES:
        raise ImmutableRowError(f"{mapper.class_.__name__} rows are append-only")


# -- contractor welfare (backend/welfare.py) -----------------------------------------------------


class WorkTime(Base):
    """Time on task of one person on one (UTC) day for one activity, from page heartbeats."""

    __tablename__ = "work_time"
    __table_args__ = (UniqueConstraint("user_id", "day", "activity"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    day: Mapped[str] = mapped_column(String(10), index=True)  # YYYY-MM-DD, UTC
    activity: Mapped[str] = mapped_column(String(16))  # "record" or "sketch"
    seconds: Mapped[float] = mapped_column(Float, default=0.0)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)


class ContractorWelfare(Base):
    """A person's daily hour cap (set by an operator) and their current stretch of work."""

    __tablename__ = "contractor_welfare"

    user_id: Mapped[int] = mapped_column(
        ForeignKey("users.id", ondelete="CASCADE"), primary_key=True
    )
    daily_hours_cap: Mapped[float | None] = mapped_column(Float)  # None: the setting
    cap_set_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    cap_set_at: Mapped[datetime | None] = mapped_column()
    stretch_started_at: Mapped[datetime | None] = mapped_column()
    last_active_at: Mapped[datetime | None] = mapped_column()
