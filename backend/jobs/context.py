"""What a job kind gets to work with: its folders, a progress callback, the database.

A job's working folder ``<jobs_dir>/<job_id>/`` outlives its attempts::

    job.json            what to run (kind, resolved config), written by the worker
    inputs/             data the job prepared for itself (e.g. a dataset's npz files)
    out/                the kind's outputs and checkpoints; an attempt that follows a dead
                        one finds the last checkpoint here and resumes from it
    attempts/<n>/       output.log (stdout+stderr), events.jsonl (progress), result.json

The subprocess writes progress to ``events.jsonl`` (one JSON object a line) rather than a
pipe so that reporting also works under torchrun, whose worker processes do not inherit the
worker's file descriptors; the worker tails the file.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from backend.core.config import Settings

EVENTS_FILE = "events.jsonl"
RESULT_FILE = "result.json"
OUTPUT_FILE = "output.log"
JOB_FILE = "job.json"


def job_dir(settings: Settings, job_id: int) -> Path:
    """The working folder of a job."""
    return settings.resolved_jobs_dir / str(job_id)


def attempt_dir(settings: Settings, job_id: int, attempt: int) -> Path:
    """The folder of one attempt of a job."""
    return job_dir(settings, job_id) / "attempts" / str(attempt)


def is_main_process() -> bool:
    """Whether this process reports (rank 0 under torchrun, always otherwise)."""
    return os.environ.get("RANK", "0") == "0"


def write_json_atomic(path: Path, value: Any) -> None:
    """Write JSON so that readers see the old file or the whole new one, never half."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with tmp.open("w") as f:
        json.dump(value, f)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


@dataclass
class JobContext:
    """Handed to ``JobKind.run`` in the job's subprocess."""

    job_id: int
    attempt: int
    kind: str
    settings: Settings
    job_dir: Path
    _events: Any = field(default=None, repr=False)

    @property
    def out_dir(self) -> Path:
        """Outputs and checkpoints; kept across attempts so that a new attempt resumes."""
        return self.job_dir / "out"

    @property
    def inputs_dir(self) -> Path:
        """Inputs the job prepared for itself; kept across attempts."""
        return self.job_dir / "inputs"

    @property
    def attempt_dir(self) -> Path:
        """This attempt's log, progress and result."""
        return self.job_dir / "attempts" / str(self.attempt)

    def report(self, event: dict[str, Any]) -> None:
        """Progress callback: ``{"step": int, "total_steps": int, "metrics": {...}}``.

        The models' training entry points take it as their ``callback``. Only the main
        process of a torchrun launch reports; the others' calls are ignored.
        """
        if not is_main_process():
            return
        if self._events is None:
            self.attempt_dir.mkdir(parents=True, exist_ok=True)
            self._events = (self.attempt_dir / EVENTS_FILE).open("a", buffering=1)
        total = event.get("total_steps")
        record = {
            "type": "progress",
            "at": time.time(),
            "step": int(event.get("step", 0)),
            "total_steps": None if total is None else int(total),
            "metrics": jsonable(dict(event.get("metrics") or {})),
        }
        self._events.write(json.dumps(record, default=str) + "\n")

    def log(self, message: str) -> None:
        """A line for the job's log (stdout is captured into it)."""
        print(message, flush=True)

    def sessionmaker(self):  # noqa: ANN201
        """A session factory on the service database, for reading inputs (not for results:
        results are written by the worker, under the lease, in ``promote``)."""
        from backend.core.db import make_engine, make_sessionmaker

        # Read-only: on SQLite a long read (exporting a dataset) must not hold the write
        # lock that the worker's heartbeats and the web server need.
        return make_sessionmaker(make_engine(self.settings.resolved_database_url, read_only=True))

    def close(self) -> None:
        """Flush and close the progress file."""
        if self._events is not None:
            self._events.close()
            self._events = None


def jsonable(value: Any) -> Any:
    """``value`` with NaN and infinities as None (JSON has neither; PostgreSQL refuses them)."""
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else None
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy and torch scalars
        try:
            return jsonable(value.item())
        except (TypeError, ValueError):
            return str(value)
    return value


@dataclass
class PromoteContext:
    """Handed to ``JobKind.promote`` in the worker, inside the settling transaction."""

    job_id: int
    attempt: int
    settings: Settings
    job_dir: Path
    created_by: int | None = None

    @property
    def out_dir(self) -> Path:
        """The job's outputs (see ``JobContext.out_dir``)."""
        return self.job_dir / "out"
