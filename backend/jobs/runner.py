"""What a worker does with one claimed job: run it in a subprocess and watch over it.

The worker's main thread (never a helper thread: PR_SET_PDEATHSIG fires when the *thread*
that forked the child exits) starts ``python -m backend.jobs.run <id> --attempt <n>``, or
``torchrun ... -m backend.jobs.run ...`` on a worker with several GPUs, in its own process
group. Then, until the subprocess exits, every ``job_heartbeat_seconds`` it

1. reads the new lines of the attempt's ``output.log`` and ``events.jsonl``;
2. in one transaction renews the lease and writes progress, metrics and the log lines,
   conditional on its lease token (``queue.heartbeat``);
3. stops the subprocess when the job is ``cancelling`` (SIGTERM, SIGKILL after the grace
   period) or when the lease is no longer its own (SIGKILL at once);
4. stops it too when it could not renew the lease for so long that the lease may be about
   to expire (database unreachable): after that another worker may claim the job, and two
   attempts must never run at once in the same folder.

When the subprocess exits 0 with a result, one transaction fences the lease, lets the kind
promote its outputs (model rows, clips) and marks the job succeeded: all of it or nothing.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from backend.core.config import Settings
from backend.core.db import transaction
from backend.jobs import queue
from backend.jobs.context import (
    EVENTS_FILE,
    JOB_FILE,
    OUTPUT_FILE,
    RESULT_FILE,
    PromoteContext,
    attempt_dir,
    job_dir,
    write_json_atomic,
)
from backend.jobs.errors import LeaseLost
from backend.jobs.kinds import get_kind
from backend.jobs.run import die_with_parent
from backend.tables import Job, JobStatus
from models.allocator import allocator_env

log = logging.getLogger("request3d.worker")

MAX_LOG_LINE = 4000
MAX_LOG_FLUSH = 64 * 1024
LOG_TAIL_ON_ERROR = 30


def build_command(
    lease: queue.Lease, *, gpus: int, distributed: bool, python: str = sys.executable
) -> list[str]:
    """The subprocess command line for one attempt of a job.

    A kind that supports DDP (``distributed``) on a worker with 2+ GPUs runs under torchrun
    (``python -m torch.distributed.run``, so it is the worker's own interpreter and venv),
    one process per GPU on this machine (``--standalone``: a local rendezvous, no service).
    """
    job = ["-m", "backend.jobs.run", str(lease.job_id), "--attempt", str(lease.attempt)]
    if distributed and gpus >= 2:
        return [
            python,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nnodes=1",
            f"--nproc-per-node={gpus}",
            *job,
        ]
    return [python, *job]


def detect_gpus(settings: Settings) -> int:
    """GPUs this worker may use: the setting, else what PyTorch sees."""
    if settings.worker_gpus is not None:
        return settings.worker_gpus
    try:
        import torch

        return torch.cuda.device_count()
    except Exception:  # noqa: BLE001 - no torch, no driver: no GPUs
        return 0


def subprocess_env(settings: Settings, *, direct: bool) -> dict[str, str]:
    """The job's environment: the worker's, with every path setting made absolute and the
    memory allocator of :mod:`models.allocator` (``REQUEST3D_ALLOCATOR``)."""
    env = allocator_env(os.environ)
    env.update(
        {
            "PYTHONUNBUFFERED": "1",
            "REQUEST3D_DATA_DIR": str(settings.data_dir.resolve()),
            "REQUEST3D_DATABASE_URL": settings.resolved_database_url,
            "REQUEST3D_ARTIFACTS_DIR": str(settings.resolved_artifacts_dir),
            "REQUEST3D_JOBS_DIR": str(settings.resolved_jobs_dir),
        }
    )
    if direct:
        env["REQUEST3D_JOB_PARENT_PID"] = str(os.getpid())
    else:
        env.pop("REQUEST3D_JOB_PARENT_PID", None)
    return env


class _Tail:
    """Reads what was appended to a file since the last call, whole lines only."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0
        self.partial = b""

    def read_lines(self, *, final: bool = False) -> list[str]:
        try:
            with self.path.open("rb") as f:
                f.seek(self.offset)
                data = f.read()
        except FileNotFoundError:
            return []
        self.offset += len(data)
        data = self.partial + data
        lines = data.split(b"\n")
        self.partial = b"" if final else lines.pop()
        return [line.decode("utf-8", errors="replace") for line in lines if line or not final]


@dataclass
class Outcome:
    """How the worker's watch over one attempt ended."""

    status: JobStatus | None
    """The job's status afterwards; None when the lease was lost (someone else has it)."""
    error: str | None = None


@dataclass
class JobRunner:
    """Runs one claimed attempt of a job to its end (see the module docstring)."""

    settings: Settings
    sessions: sessionmaker[Session]
    lease: queue.Lease
    stop: threading.Event = field(default_factory=threading.Event)
    gpus: int | None = None
    code_changed: Callable[[], bool] | None = None
    """Asked when the subprocess has exited: True hands the job back unpromoted (the code on
    disk is no longer the code this process promotes with; ``backend.worker``)."""

    def __post_init__(self) -> None:
        self.kind = get_kind(self.lease.kind)
        self.folder = job_dir(self.settings, self.lease.job_id)
        self.attempt_folder = attempt_dir(self.settings, self.lease.job_id, self.lease.attempt)
        self.output = _Tail(self.attempt_folder / OUTPUT_FILE)
        self.events = _Tail(self.attempt_folder / EVENTS_FILE)
        self.step: int | None = None
        self.total_steps: int | None = None
        self.metrics: dict[str, Any] | None = None
        self.log_tail: list[str] = []
        self.log_chars = 0  # characters of this attempt's output written to the database
        self.log_cut = False  # the database log reached job_log_max_chars
        self.process: subprocess.Popen[bytes] | None = None
        self.handed_back_for_new_code = False

    # -- the subprocess ---------------------------------------------------------------

    def _start(self) -> subprocess.Popen[bytes]:
        self.attempt_folder.mkdir(parents=True, exist_ok=True)
        (self.folder / "out").mkdir(parents=True, exist_ok=True)
        write_json_atomic(
            self.folder / JOB_FILE,
            {"job_id": self.lease.job_id, "kind": self.lease.kind, "config": self.lease.config},
        )
        gpus = self.gpus if self.gpus is not None else 0
        if self.kind.distributed and self.gpus is None:
            gpus = detect_gpus(self.settings)
        command = build_command(self.lease, gpus=gpus, distributed=self.kind.distributed)
        direct = command[1:3] != ["-m", "torch.distributed.run"]
        log.info("job %s attempt %s: %s", self.lease.job_id, self.lease.attempt, command)
        out = (self.attempt_folder / OUTPUT_FILE).open("ab")
        try:
            return subprocess.Popen(
                command,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                env=subprocess_env(self.settings, direct=direct),
                start_new_session=True,  # own process group: cancel reaches torchrun's children
                preexec_fn=functools.partial(_child_setup, self.settings.job_nice),
            )
        finally:
            out.close()

    def _signal(self, sig: int) -> None:
        # The whole group: torchrun's children too, even after torchrun itself exited.
        if self.process is None:
            return
        try:
            os.killpg(self.process.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def _kill_now(self) -> None:
        self._signal(signal.SIGKILL)
        if self.process is not None:
            self.process.wait()

    def _terminate(self) -> None:
        """SIGTERM, then SIGKILL after the grace period."""
        self._signal(signal.SIGTERM)
        if self.process is None:
            return
        try:
            self.process.wait(timeout=self.settings.job_cancel_grace_seconds)
        except subprocess.TimeoutExpired:
            pass
        self._kill_now()  # after the grace period, and stragglers of the group

    # -- progress ---------------------------------------------------------------------

    def _collect(self, *, final: bool = False) -> tuple[list[tuple[int, dict[str, Any]]], str]:
        rows: list[tuple[int, dict[str, Any]]] = []
        for line in self.events.read_lines(final=final):
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                continue
            if event.get("type") != "progress":
                continue
            self.step = int(event.get("step") or 0)
            if event.get("total_steps") is not None:
                self.total_steps = int(event["total_steps"])
            self.metrics = event.get("metrics") or {}
            rows.append((self.step, self.metrics))
        lines = [
            line if len(line) <= MAX_LOG_LINE else line[:MAX_LOG_LINE] + " [line truncated]"
            for line in self.output.read_lines(final=final)
        ]
        self.log_tail = (self.log_tail + lines)[-LOG_TAIL_ON_ERROR:]
        text = "\n".join(lines)
        if len(text) > MAX_LOG_FLUSH:
            half = MAX_LOG_FLUSH // 2
            skipped = len(text) - 2 * half
            text = f"{text[:half]}\n[... {skipped} characters skipped ...]\n{text[-half:]}"
        return rows, self._within_log_cap(text)

    def _within_log_cap(self, text: str) -> str:
        """The part of ``text`` the database may still take (``job_log_max_chars``)."""
        cap = self.settings.job_log_max_chars
        if not text or self.log_cut:
            return ""
        if self.log_chars + len(text) <= cap:
            self.log_chars += len(text)
            return text
        kept = text[: cap - self.log_chars]
        self.log_chars, self.log_cut = cap, True
        path = self.attempt_folder / OUTPUT_FILE
        return (
            f"{kept}\n[log cut: this attempt's log in the database reached {cap} characters "
            f"(job_log_max_chars); the whole output is in {path}]"
        )

    def _heartbeat(self, *, final: bool = False) -> JobStatus:
        rows, text = self._collect(final=final)
        with transaction(self.sessions) as session:
            return queue.heartbeat(
                session,
                self.lease,
                lease_seconds=self.settings.job_lease_seconds,
                step=self.step,
                total_steps=self.total_steps,
                metrics=self.metrics,
                metric_rows=rows,
                log_text=text,
            )

    # -- the watch --------------------------------------------------------------------

    def run(self) -> Outcome:
        """Run the attempt to its end; returns how it ended."""
        lease_s = self.settings.job_lease_seconds
        beat_s = min(self.settings.job_heartbeat_seconds, lease_s / 3)
        # Stop the subprocess this long before the lease could expire if renewals fail.
        margin = min(lease_s / 2, max(2 * beat_s, lease_s / 5))
        renewed = time.monotonic()  # the claim just set the lease
        try:
            self.process = self._start()
        except OSError as exc:
            return self._fail(f"could not start the job's subprocess: {exc}")
        next_beat = time.monotonic() + beat_s
        while True:
            exited = self.process.poll() is not None
            if self.stop.is_set() and not exited:
                log.info("worker stopping: handing job %s back", self.lease.job_id)
                self._terminate()
                return self._release()
            now = time.monotonic()
            if now >= next_beat or exited:
                sent = time.monotonic()
                try:
                    status = self._heartbeat(final=exited)
                    renewed = sent
                except LeaseLost:
                    log.warning("job %s: lease lost; stopping it", self.lease.job_id)
                    self._kill_now()
                    return Outcome(None, "lease lost")
                except SQLAlchemyError as exc:
                    log.warning("job %s: heartbeat failed: %s", self.lease.job_id, exc)
                    status = JobStatus.running
                    if time.monotonic() > renewed + lease_s - margin:
                        log.error(
                            "job %s: could not renew the lease in time; stopping the job so "
                            "that it never runs twice",
                            self.lease.job_id,
                        )
                        self._kill_now()
                        return Outcome(None, "lease could not be renewed")
                next_beat = time.monotonic() + beat_s
                if status == JobStatus.cancelling:
                    log.info("job %s: cancelled; stopping it", self.lease.job_id)
                    self._terminate()
                    return self._settle_cancelled()
                if exited:
                    break
            self.stop.wait(min(0.1, beat_s / 4))
        return self._finish(self.process.returncode)

    # -- endings ----------------------------------------------------------------------

    def _finish(self, returncode: int) -> Outcome:
        if self.code_changed is not None and self.code_changed():
            log.warning(
                "job %s: the code on disk changed while it ran; handing it back unpromoted",
                self.lease.job_id,
            )
            self.handed_back_for_new_code = True
            return self._release()
        result_path = self.attempt_folder / RESULT_FILE
        if returncode != 0 or not result_path.exists():
            tail = "\n".join(self.log_tail[-LOG_TAIL_ON_ERROR:])
            why = f"exited with status {returncode}" if returncode else "wrote no result"
            return self._fail(f"The job's subprocess {why}. Last lines of its output:\n{tail}")
        try:
            result = json.loads(result_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            return self._fail(f"could not read the job's result: {exc}")
        try:
            with transaction(self.sessions) as session:
                status = queue.fence(session, self.lease)
                if status == JobStatus.cancelling:
                    queue.mark_cancelled(session, self.lease)
                    return Outcome(JobStatus.cancelled)
                job = session.get(Job, self.lease.job_id)
                ctx = PromoteContext(
                    job_id=self.lease.job_id,
                    attempt=self.lease.attempt,
                    settings=self.settings,
                    job_dir=self.folder,
                    created_by=job.created_by if job else None,
                )
                config = self.kind.Config.model_validate(self.lease.config)
                promoted = self.kind.promote(session, config, result, ctx)
                queue.mark_succeeded(session, self.lease, result=promoted or {})
            log.info("job %s succeeded", self.lease.job_id)
            return Outcome(JobStatus.succeeded)
        except LeaseLost:
            log.warning("job %s: lease lost before its outputs were promoted", self.lease.job_id)
            return Outcome(None, "lease lost")
        except Exception as exc:  # noqa: BLE001 - a bad promotion fails the attempt, not the worker
            log.exception("job %s: promoting its outputs failed", self.lease.job_id)
            return self._fail(f"promoting the job's outputs failed: {type(exc).__name__}: {exc}")

    def _fail(self, error: str) -> Outcome:
        try:
            with transaction(self.sessions) as session:
                status = queue.mark_failed(
                    session,
                    self.lease,
                    error=error,
                    retry_delay_seconds=self.settings.job_retry_delay_seconds,
                )
        except LeaseLost:
            return Outcome(None, "lease lost")
        log.warning("job %s attempt %s failed (%s)", self.lease.job_id, self.lease.attempt, status)
        return Outcome(status, error)

    def _settle_cancelled(self) -> Outcome:
        try:
            self._heartbeat(final=True)
        except (LeaseLost, SQLAlchemyError):
            pass
        try:
            with transaction(self.sessions) as session:
                queue.fence(session, self.lease)
                queue.mark_cancelled(session, self.lease)
        except LeaseLost:
            return Outcome(None, "lease lost")
        return Outcome(JobStatus.cancelled)

    def _release(self) -> Outcome:
        try:
            self._heartbeat(final=True)
        except (LeaseLost, SQLAlchemyError):
            pass
        try:
            with transaction(self.sessions) as session:
                queue.release(session, self.lease)
        except LeaseLost:
            return Outcome(None, "lease lost")
        return Outcome(JobStatus.queued)


def _child_setup(nice: int) -> None:
    # Runs in the child between fork and exec. torchrun gets SIGTERM (it then stops its own
    # workers); a direct job gets it too and backend.jobs.run upgrades it to SIGKILL.
    die_with_parent(signal.SIGTERM)
    if nice:
        os.nice(nice)
