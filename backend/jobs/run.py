"""The job subprocess: ``python -m backend.jobs.run <job_id> --attempt <n>``.

Started by a worker (``backend.jobs.runner``), directly or under torchrun. It reads what to
run from ``<jobs_dir>/<job_id>/job.json``, runs the kind, and writes the kind's result to
``attempts/<n>/result.json``. It never writes job state to the database: the worker does,
under its lease.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import traceback

from backend.core.config import get_settings
from backend.jobs.context import (
    JOB_FILE,
    RESULT_FILE,
    JobContext,
    is_main_process,
    job_dir,
    jsonable,
    write_json_atomic,
)
from backend.jobs.kinds import get_kind, load_kinds

try:  # loaded here, not in the forked child: dlopen between fork and exec is unsafe
    import ctypes

    _LIBC = ctypes.CDLL("libc.so.6", use_errno=True)
except OSError:  # not Linux
    _LIBC = None


def die_with_parent(sig: int = signal.SIGKILL) -> None:
    """Ask Linux to send ``sig`` to this process when its parent dies (PR_SET_PDEATHSIG).

    A worker killed with SIGKILL must not leave its job running: another worker will claim
    the job once the lease expires and resume it in the same folder.
    """
    if _LIBC is not None:
        _LIBC.prctl(1, sig)  # PR_SET_PDEATHSIG


def main(argv: list[str] | None = None) -> int:
    """Run one attempt of one job; exit status 0 on success."""
    parser = argparse.ArgumentParser(prog="python -m backend.jobs.run")
    parser.add_argument("job_id", type=int)
    parser.add_argument("--attempt", type=int, required=True)
    args = parser.parse_args(argv)

    die_with_parent()
    parent = os.environ.get("REQUEST3D_JOB_PARENT_PID")
    if parent and os.getppid() != int(parent):  # the worker died before prctl took effect
        return 1
    settings = get_settings()
    load_kinds(settings.extra_job_kinds)
    folder = job_dir(settings, args.job_id)
    spec = json.loads((folder / JOB_FILE).read_text())
    kind = get_kind(spec["kind"])
    config = kind.Config.model_validate(spec["config"])
    ctx = JobContext(
        job_id=args.job_id, attempt=args.attempt, kind=kind.name, settings=settings, job_dir=folder
    )
    ctx.out_dir.mkdir(parents=True, exist_ok=True)
    ctx.inputs_dir.mkdir(parents=True, exist_ok=True)
    ctx.attempt_dir.mkdir(parents=True, exist_ok=True)
    print(f"job {args.job_id} attempt {args.attempt}: {kind.name} ({config.preset})", flush=True)
    try:
        result = kind.run(config, ctx)
    except Exception:
        traceback.print_exc()
        return 1
    finally:
        ctx.close()
    if is_main_process():
        write_json_atomic(ctx.attempt_dir / RESULT_FILE, jsonable(result or {}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
