"""The one settings object of the service.

Every field is read from an environment variable named ``REQUEST3D_<FIELD>`` (for
example ``REQUEST3D_DATA_DIR``) or from a ``.env`` file in the working directory.
The defaults are the *embedded* mode: SQLite and artifacts in a local data folder,
one worker started beside the server. Setting ``REQUEST3D_DATABASE_URL`` to a
``postgresql+psycopg://`` URL switches to the *scaled* mode with no other change.
"""

from __future__ import annotations

import math
import secrets
import zlib
from collections import Counter
from functools import cached_property
from pathlib import Path

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

PLACEHOLDER_SECRETS = frozenset({"changethis", "changeme", "secret", "password", ""})
MIN_SECRET_BITS = 80
"""Least estimated strength of REQUEST3D_SECRET_KEY (32 random hex characters score 95-125,
``changeme-changeme-changeme-changeme`` 35)."""


def secret_strength_bits(raw: str) -> float:
    """A rough upper bound on the randomness of a key, in bits: the Shannon entropy of its
    characters times its length, cut down to what zlib leaves of it (a repeated word such as
    ``changeme-changeme-...`` scores high on the first and low on the second). Generated keys
    score far above :data:`MIN_SECRET_BITS`; this catches typed and patterned ones, not
    every weak key."""
    n = len(raw)
    if n == 0:
        return 0.0
    counts = Counter(raw)
    shannon = -sum(c / n * math.log2(c / n) for c in counts.values()) * n
    # zlib's header and checksum take about 8 bytes; a random string barely compresses.
    compressed = max(len(zlib.compress(raw.encode(), 9)) - 8, 0)
    return shannon * min(1.0, compressed / n)


class Settings(BaseSettings):
    """Service configuration (environment prefix ``REQUEST3D_``)."""

    model_config = SettingsConfigDict(
        env_prefix="REQUEST3D_", env_file=".env", extra="ignore", frozen=True
    )

    data_dir: Path = Field(
        Path("./var"),
        description="Folder for everything the embedded mode stores: the SQLite database, "
        "the artifact store, the generated secret key and job working folders.",
    )
    database_url: str | None = Field(
        None,
        description="SQLAlchemy database URL. Default: sqlite:///<data_dir>/request3d.db. "
        "A postgresql+psycopg:// URL switches to the scaled mode.",
    )
    artifacts_dir: Path | None = Field(
        None,
        description="Root of the content-addressed artifact store (frames, checkpoints, clip "
        "media). Default: <data_dir>/artifacts. Share it between machines in the scaled mode.",
    )
    host: str = Field("127.0.0.1", description="Interface `request3d serve` listens on.")
    port: int = Field(8000, ge=1, le=65535, description="TCP port `request3d serve` listens on.")
    public_url: str | None = Field(
        None,
        description="The URL people open in their browser (used in printed links and as the "
        "allowed WebSocket Origin). Default: http://<host>:<port>.",
    )
    allowed_origins: list[str] = Field(
        default_factory=list,
        description="Extra browser origins allowed to open the teleop WebSocket, besides "
        'public_url (JSON list, e.g. ["https://request3d.example.org"]).',
    )
    secret_key: SecretStr | None = Field(
        None,
        description="Key that signs session cookies and CSRF tokens (at least 32 characters). "
        "Embedded mode generates one into <data_dir>/secret_key when unset; the scaled mode "
        "requires it.",
    )
    embedded_worker: bool | None = Field(
        None,
        description="Start one job worker beside `request3d serve`. Default: true with SQLite, "
        "false with PostgreSQL (run `request3d worker` on the GPU machines instead).",
    )
    log_level: str = Field("info", description="Log level of the server and workers.")
    session_hours: float = Field(
        168.0, gt=0, description="How long a browser session cookie stays valid, in hours."
    )
    login_link_hours: float = Field(
        72.0, gt=0, description="How long a one-time login link (/login?once=...) stays valid."
    )
    login_failures_per_user: int = Field(
        5,
        ge=1,
        description="Failed logins allowed per username from one client address within "
        "login_window_s before 429 (other addresses can still sign in to the account).",
    )
    login_failures_per_account: int = Field(
        100,
        ge=1,
        description="Failed logins allowed per username from all addresses together within "
        "login_window_s; over it only addresses without failed logins get through, so "
        "guessing from many addresses stays slow and the owner is not locked out.",
    )
    login_failures_per_ip: int = Field(
        20,
        ge=1,
        description="Failed logins allowed per client address within login_window_s before 429.",
    )
    login_window_s: float = Field(
        300.0, gt=0, description="Window in seconds over which failed logins are counted."
    )
    auth_cache_seconds: float = Field(
        1.0,
        ge=0,
        le=300,
        description="How long a checked bearer token or session cookie is trusted without "
        "another database lookup. Revocations made by this server apply at once; those made "
        "by another process (a second server, the CLI) within this many seconds. 0: look up "
        "every request.",
    )
    max_body_bytes: int = Field(
        1024 * 1024,
        ge=1024,
        description="Largest accepted HTTP request body in bytes; larger ones get 413.",
    )
    sketch_lease_minutes: float = Field(
        10.0, gt=0, description="How long a clip from the sketch queue stays leased (renewable)."
    )
    sketches_per_clip: int = Field(
        1, ge=1, description="How many contractors sketch each clip (clips may override it)."
    )

    # Jobs and workers (backend/jobs, backend/worker.py).
    jobs_dir: Path | None = Field(
        None,
        description="Working folders of jobs (inputs, checkpoints, logs), one per job id. "
        "Default: <data_dir>/jobs in the embedded mode, <artifacts_dir>/jobs in the scaled "
        "mode, so that a worker on another machine can resume a job from its checkpoint.",
    )
    job_lease_seconds: float = Field(
        30.0,
        gt=0,
        description="How long a worker's claim on a job lasts without a heartbeat. A worker "
        "that dies loses its jobs after this long; another worker then resumes them.",
    )
    job_heartbeat_seconds: float = Field(
        2.0,
        gt=0,
        description="How often a worker renews its lease and writes a job's progress, "
        "metrics and logs to the database (also how quickly it notices a cancel).",
    )
    job_poll_seconds: float = Field(
        1.0, gt=0, description="How often an idle worker looks for a queued job."
    )
    job_max_attempts: int = Field(
        3,
        ge=1,
        description="Attempts a job gets (a failed run or a lost worker uses one) before it "
        "is marked failed; a retry grants this many more.",
    )
    job_retry_delay_seconds: float = Field(
        10.0,
        ge=0,
        description="Wait before a failed attempt runs again; doubles with every attempt.",
    )
    job_cancel_grace_seconds: float = Field(
        10.0,
        ge=0,
        description="After SIGTERM, how long a cancelled job's subprocess may take to exit "
        "before it gets SIGKILL.",
    )
    job_log_max_chars: int = Field(
        4_000_000,
        ge=0,
        description="Characters of a job attempt's output kept in the database (the "
        "dashboard's log view); beyond them one line says the log was cut and where the "
        "whole output is: output.log in the attempt's folder, which keeps everything.",
    )
    job_nice: int = Field(
        10,
        ge=0,
        le=19,
        description="Niceness of job subprocesses: on a machine that also serves teleop (the "
        "embedded mode) training must not take CPU from the 60 Hz arena.",
    )
    worker_gpus: int | None = Field(
        None,
        ge=0,
        description="GPUs a worker may use; with 2 or more it launches training jobs under "
        "torchrun, one process per GPU. Default: torch.cuda.device_count().",
    )
    extra_job_kinds: list[str] = Field(
        default_factory=list,
        description="Python modules to import for additional job kinds (plugins, the "
        'test suite\'s kinds), as a JSON list, e.g. ["mylab.jobs"].',
    )

    # Teleop (backend/teleop).
    teleop_tick_hz: float = Field(
        60.0,
        gt=0,
        le=240,
        description="Steps per second of the server-side arena in the real-time teleop "
        "stream (the paper's interface ran at 60 Hz).",
    )
    teleop_jpeg_quality: int = Field(
        80, ge=10, le=100, description="JPEG quality of the frames sent to teleop clients."
    )
    teleop_max_sessions: int = Field(
        200,
        ge=1,
        description="Teleop connections one server process accepts at once; more are "
        "refused at the handshake with HTTP 503 (try again later).",
    )
    teleop_processes: int | None = Field(
        None,
        ge=1,
        description="Arena processes that step the teleop sessions of one server (physics "
        "and rendering need the GIL, so sessions spread over processes). Default: one per "
        "CPU core.",
    )
    teleop_pin_cores: bool = Field(
        False,
        description="Pin each teleop arena process to one CPU core of those this server may "
        "use (round robin, os.sched_setaffinity), so that its caches stay its own between "
        "ticks; for a host that runs nothing else on those cores (docs/benchmarks.md, "
        "Teleop).",
    )
    teleop_idle_timeout_seconds: float = Field(
        300.0,
        gt=0,
        description="A teleop connection that sends no input for this long is closed (the "
        "episode so far is stored, flagged incomplete).",
    )
    teleop_prepare: bool = Field(
        True,
        description="Opening /record/<variant> prepares an arena of that variant (starts an "
        "arena process if none is free and builds the arena in it), so the first frame comes "
        "within tens of milliseconds of the click instead of after the process's start-up "
        "(1.6-3.7 s on 2 shared cores). A prepared arena is no session and no episode.",
    )
    teleop_journal_seconds: float = Field(
        1.0,
        ge=0,
        le=60,
        description="How often each server writes its teleop episodes in progress (their "
        "keys and seeds, a few bytes a step) to the database, so that another server can "
        "store them, flagged incomplete, if this one's host dies; 0 turns it off (an arena "
        "process that dies is still covered, by the web process's memory).",
    )
    teleop_journal_stale_seconds: float = Field(
        30.0,
        gt=0,
        description="A written teleop episode its server has not touched for this long "
        "belongs to a server that stopped: any server rebuilds and stores it. Keep it well "
        "above teleop_journal_seconds and the longest pause a live server may take.",
    )
    teleop_spare_arena_seconds: float = Field(
        600.0,
        gt=0,
        description="An arena no session uses (prepared by a record page, or left by a "
        "session for the next one) is closed after this long; the arena process stays.",
    )

    # Contractor welfare and the browser pages (backend/welfare.py, backend/pages.py).
    welfare_heartbeat_seconds: float = Field(
        15.0,
        ge=1,
        le=300,
        description="How often the recording and sketching pages report that someone is "
        "working; time on task is credited between reports, at most twice this per report.",
    )
    welfare_break_minutes: float = Field(
        50.0,
        gt=0,
        description="After this many minutes of work without a break the contractor pages "
        "remind the person to take one.",
    )
    welfare_break_gap_minutes: float = Field(
        5.0,
        gt=0,
        description="A pause in work at least this long counts as a break (it ends the "
        "stretch the break reminder counts).",
    )
    welfare_daily_hours_cap: float = Field(
        6.0,
        ge=0,
        le=24,
        description="Hours a contractor may record and sketch per UTC day before new work is "
        "refused, unless an operator set their own cap on /admin/contractors. 0: no cap.",
    )
    probe_tick_hz: float = Field(
        15.0,
        gt=0,
        le=60,
        description="Steps per second of the learned simulator in the interactive probe "
        "(/admin/probe); each step decodes a frame and runs the reward models.",
    )

    # Learned models in the web process (backend/inference.py).
    inference_slots: int = Field(
        2,
        ge=1,
        le=64,
        description="Learned-model calls the web process runs at once (open-loop strips, "
        "the sketch ranking, probe steps); more wait for a free slot.",
    )
    inference_wait_seconds: float = Field(
        30.0,
        gt=0,
        le=600,
        description="How long a learned-model call waits for a free slot before the request "
        "is refused with HTTP 503 inference_busy (try again later).",
    )
    inference_threads: int | None = Field(
        1,
        ge=1,
        le=256,
        description="PyTorch intra-op threads of a process started by `request3d serve` "
        "(each inference slot uses up to this many cores); unset for PyTorch's default "
        "(every core).",
    )

    @field_validator("secret_key")
    @classmethod
    def _refuse_placeholder_secret(cls, value: SecretStr | None) -> SecretStr | None:
        if value is None:
            return None
        raw = value.get_secret_value()
        how = "generate one with: python -c 'import secrets; print(secrets.token_urlsafe(48))'"
        if raw.lower() in PLACEHOLDER_SECRETS or len(raw) < 32:
            raise ValueError(
                "REQUEST3D_SECRET_KEY must be a random string of at least 32 characters, "
                f"not a placeholder; {how}"
            )
        bits = secret_strength_bits(raw)
        if bits < MIN_SECRET_BITS:
            raise ValueError(
                f"REQUEST3D_SECRET_KEY looks guessable (about {bits:.0f} bits: repeated "
                f"characters or a repeated pattern; at least {MIN_SECRET_BITS} needed); {how}"
            )
        return value

    @model_validator(mode="after")
    def _scaled_mode_needs_secret(self) -> Settings:
        if not self.is_embedded and self.secret_key is None:
            raise ValueError(
                "REQUEST3D_SECRET_KEY is required with a PostgreSQL database (scaled mode): "
                "every server must sign cookies with the same key."
            )
        return self

    @cached_property
    def resolved_database_url(self) -> str:
        """The database URL with the embedded default filled in."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'request3d.db').resolve()}"

    @property
    def is_embedded(self) -> bool:
        """True when the database is SQLite (the embedded mode)."""
        url = self.database_url or "sqlite://"
        return url.startswith("sqlite")

    @property
    def resolved_artifacts_dir(self) -> Path:
        """The artifact store root with the default filled in."""
        return (self.artifacts_dir or self.data_dir / "artifacts").resolve()

    @property
    def resolved_jobs_dir(self) -> Path:
        """Job working folders with the default filled in (shared in the scaled mode)."""
        if self.jobs_dir is not None:
            return self.jobs_dir.resolve()
        if self.is_embedded:
            return (self.data_dir / "jobs").resolve()
        return self.resolved_artifacts_dir / "jobs"

    @property
    def resolved_public_url(self) -> str:
        """The URL printed for people to open."""
        return self.public_url or f"http://{self.host}:{self.port}"

    @property
    def run_embedded_worker(self) -> bool:
        """Whether `request3d serve` starts a worker beside itself."""
        return self.is_embedded if self.embedded_worker is None else self.embedded_worker

    def signing_key(self) -> str:
        """The secret signing key; in embedded mode generated once into the data folder."""
        if self.secret_key is not None:
            return self.secret_key.get_secret_value()
        path = self.data_dir / "secret_key"
        if not path.exists():
            self.data_dir.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(secrets.token_urlsafe(48))
            tmp.chmod(0o600)
            tmp.replace(path)
        return path.read_text().strip()


def get_settings() -> Settings:
    """Read the settings from the environment (a fresh object every call)."""
    return Settings()


def redact_url(url: str) -> str:
    """The URL without its credentials: its scheme and what follows the '@'."""
    scheme, sep, rest = url.partition("://")
    if sep and "@" in rest:
        return f"{scheme}://***@{rest.rsplit('@', 1)[1]}"
    return url


def database_url_problem(url: str | None) -> str | None:
    """Why ``url`` is not a database URL SQLAlchemy can open, or None."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError, NoSuchModuleError

    if url is None:
        return None
    example = "e.g. sqlite:////abs/path/request3d.db or postgresql+psycopg://user:pw@host/db"
    try:
        make_url(url).get_dialect()
    except NoSuchModuleError:  # an ArgumentError too: first
        return (
            f"REQUEST3D_DATABASE_URL={redact_url(url)!r} names a database SQLAlchemy has no "
            f"driver for ({example})"
        )
    except ArgumentError:
        return (
            f"REQUEST3D_DATABASE_URL={redact_url(url)!r} is not a valid SQLAlchemy URL ({example})"
        )
    return None


def settings_error_message(exc: Exception) -> str:
    """One line for a ``Settings`` ValidationError: each bad ``REQUEST3D_*`` variable and why.

    A database URL that is not one comes first: the other checks (a PostgreSQL database needs
    a secret key...) read the URL, so their message would be beside the point."""
    errors = exc.errors()  # type: ignore[attr-defined]
    for error in errors:
        values = error.get("input")
        if not error.get("loc") and isinstance(values, dict):
            problem = database_url_problem(values.get("database_url"))
            if problem:
                return problem
    parts = []
    for error in errors:
        msg = str(error.get("msg", "")).removeprefix("Value error, ")
        loc = error.get("loc") or ()
        if loc:
            field = str(loc[0])
            got = "" if field == "secret_key" else f" (got {error.get('input')!r})"
            if field == "database_url":
                problem = database_url_problem(error.get("input"))
                if problem:
                    parts.append(problem)
                    continue
            msg = f"REQUEST3D_{field.upper()}: {msg}{got}"
        parts.append(msg)
    return "; ".join(parts)
