"""A test-only job kind, loaded through REQUEST3D_EXTRA_JOB_KINDS.

``test_counter`` counts to ``steps``, one step every ``step_seconds``, and checkpoints its
counter into ``out/counter.json`` after every step, as a training job checkpoints its model:
a new attempt resumes from the checkpoint. Every attempt appends a line to ``out/runs.jsonl``
(with the memory allocator it runs under) and writes its pid to ``out/pid.<attempt>`` so
tests can see who ran and when.
"""

from __future__ import annotations

import json
import os
import signal
import time
from typing import Any

from pydantic import Field
from sqlalchemy.orm import Session

from backend.jobs.context import JobContext, PromoteContext, write_json_atomic
from backend.jobs.kinds import JobConfig, JobKind, register
from backend.tables import AuditEntry
from models.allocator import current_allocator


class CounterConfig(JobConfig):
    """Count to ``steps``."""

    steps: int = Field(5, ge=1, le=100_000, description="Steps to count.")
    step_seconds: float = Field(0.0, ge=0, description="Sleep per step.")
    fail_attempts: int = Field(0, ge=0, description="Attempts up to this one exit with 1.")
    fail_promote: bool = Field(False, description="Raise in promote (after writing a row).")
    ignore_sigterm: bool = Field(False, description="Ignore SIGTERM (tests SIGKILL).")
    noisy: bool = Field(False, description="Print a line per step.")


class Counter(JobKind):
    name = "test_counter"
    title = "Count (test only)"
    Config = CounterConfig
    presets = {"tiny": {"steps": 3}, "small": {}}

    def run(self, config: CounterConfig, ctx: JobContext) -> dict[str, Any]:
        if config.ignore_sigterm:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        (ctx.out_dir / f"pid.{ctx.attempt}").write_text(str(os.getpid()))
        checkpoint = ctx.out_dir / "counter.json"
        start = json.loads(checkpoint.read_text())["count"] if checkpoint.exists() else 0
        with (ctx.out_dir / "runs.jsonl").open("a") as f:
            line = {"attempt": ctx.attempt, "start": start, "allocator": current_allocator()}
            f.write(json.dumps({**line, "t": time.time()}) + "\n")
        if ctx.attempt <= config.fail_attempts:
            raise RuntimeError(f"failing attempt {ctx.attempt} on purpose")
        for count in range(start + 1, config.steps + 1):
            time.sleep(config.step_seconds)
            write_json_atomic(checkpoint, {"count": count})
            ctx.report(
                {"step": count, "total_steps": config.steps, "metrics": {"losses/count": count}}
            )
            if config.noisy:
                print(f"counted {count}", flush=True)
        with (ctx.out_dir / "runs.jsonl").open("a") as f:
            f.write(json.dumps({"attempt": ctx.attempt, "end": config.steps, "t": time.time()}))
            f.write("\n")
        return {"count": config.steps, "resumed_from": start}

    def promote(
        self, session: Session, config: CounterConfig, result: dict[str, Any], ctx: PromoteContext
    ) -> dict[str, Any]:
        session.add(AuditEntry(action="test.promote", target=f"job:{ctx.job_id}", details=result))
        session.flush()
        if config.fail_promote:
            raise RuntimeError("promotion fails on purpose")
        return result


register(Counter())
