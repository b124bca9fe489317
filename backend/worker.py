"""The job worker process (``request3d worker``).

One worker runs one job at a time: it claims the next runnable job (see
``backend.jobs.queue``), runs it in a subprocess (``backend.jobs.runner``) and claims the
next. Run as many workers as you like, on as many machines, against one PostgreSQL database
and a shared jobs folder; on a machine with several GPUs one worker trains across all of them
with torchrun (or run one worker per GPU with ``CUDA_VISIBLE_DEVICES``).

SIGTERM or SIGINT stop the worker gracefully: the running job's subprocess is stopped and
the job is handed back without using up an attempt; the next worker resumes it.

When the service's code on disk changes under a running worker (an upgrade), the worker
claims nothing more, hands back a finished job before promoting it (its outputs stay in the
job's folder, so the new code resumes or promotes them), and raises :class:`CodeChanged`;
``request3d worker`` then restarts itself with the new code (``backend.jobs.code_stamp``).
"""

from __future__ import annotations

import logging
import os
import secrets
import signal
import socket
import threading

from sqlalchemy.exc import SQLAlchemyError

from backend.artifacts import ArtifactStore
from backend.core.config import Settings
from backend.core.db import make_engine, make_sessionmaker, transaction
from backend.deployment import check_store
from backend.jobs import queue
from backend.jobs.code_stamp import CodeWatch, package_roots
from backend.jobs.kinds import load_kinds
from backend.jobs.runner import JobRunner, Outcome
from models.allocator import allocator_env

log = logging.getLogger("request3d.worker")


class CodeChanged(Exception):
    """The code on disk is not the code this worker runs: restart the worker."""


def make_worker_id() -> str:
    """A readable id that is unique per worker process: host, pid, a random suffix."""
    return f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(2)}"


def _stop_once(stop: threading.Event):  # noqa: ANN202
    """A signal handler that sets ``stop`` once.

    A handler runs in the main thread between bytecodes, so a second signal can arrive while
    the first handler is inside ``Event.set`` holding its lock; a second ``set`` would then
    wait on that lock forever (seen: a worker that got SIGTERM twice never exited). The plain
    flag, set before the lock is taken, makes every later signal a no-op.
    """
    state = {"stopping": False}

    def handler(signum: int, frame: object) -> None:
        if state["stopping"]:
            return
        state["stopping"] = True
        stop.set()

    return handler


def run_worker(
    settings: Settings,
    *,
    once: bool = False,
    kinds: list[str] | None = None,
    stop: threading.Event | None = None,
    install_signal_handlers: bool = True,
) -> list[Outcome]:
    """Claim and run jobs until stopped (or, with ``once``, at most one job).

    ``kinds`` limits the worker to those job kinds (e.g. keep CPU-only machines off
    training). Returns the outcomes of the jobs it ran. Raises :class:`CodeChanged` when
    the service's code on disk changes (``backend.jobs.code_stamp``).
    """
    allocator_env()  # a bad REQUEST3D_ALLOCATOR fails here, not at the first job's start
    stop = stop or threading.Event()
    if install_signal_handlers:
        handler = _stop_once(stop)
        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
    registry = load_kinds(settings.extra_job_kinds)
    unknown = sorted(set(kinds or ()) - set(registry))
    if unknown:
        raise ValueError(f"unknown job kind(s) {unknown}; this worker knows {sorted(registry)}")
    # Never claim a job this worker cannot run (a kind from a plugin it did not load).
    kinds = sorted(kinds) if kinds else sorted(registry)
    engine = make_engine(settings.resolved_database_url)
    sessions = make_sessionmaker(engine)
    # A worker with another artifact folder than the servers' would train on blobs it cannot
    # find: refused at start-up, like a mismatched server (backend.deployment).
    check_store(sessions, ArtifactStore.from_settings(settings))
    worker_id = make_worker_id()
    code_changed = CodeWatch(package_roots(settings.extra_job_kinds)).changed
    outcomes: list[Outcome] = []
    log.info(
        "worker %s started (database %s, jobs in %s)",
        worker_id,
        settings.resolved_database_url.split("@")[-1],
        settings.resolved_jobs_dir,
    )
    try:
        while not stop.is_set():
            if code_changed():
                raise CodeChanged(f"worker {worker_id}: the code on disk changed; restarting")
            try:
                with transaction(sessions) as session:
                    lease = queue.claim(
                        session,
                        worker_id=worker_id,
                        lease_seconds=settings.job_lease_seconds,
                        kinds=kinds,
                    )
            except SQLAlchemyError as exc:
                log.warning("worker %s: could not claim a job: %s", worker_id, exc)
                stop.wait(settings.job_poll_seconds)
                continue
            if lease is None:
                if once:
                    break
                stop.wait(settings.job_poll_seconds)
                continue
            log.info("worker %s claimed job %s attempt %s", worker_id, lease.job_id, lease.attempt)
            runner = JobRunner(settings, sessions, lease, stop=stop, code_changed=code_changed)
            outcomes.append(runner.run())
            if runner.handed_back_for_new_code:
                raise CodeChanged(
                    f"worker {worker_id}: the code on disk changed while job {lease.job_id} ran; "
                    "handed it back unpromoted; restarting"
                )
            if once:
                break
    finally:
        engine.dispose()
        log.info("worker %s stopped", worker_id)
    return outcomes
