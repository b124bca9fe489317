"""Job kind `evaluate_dynamics` (placeholder until wired to models/)."""

from __future__ import annotations

from backend.jobs.kinds import JobConfig, JobKind, register


class Config(JobConfig):
    """Config of a evaluate_dynamics job."""


class Kind(JobKind):
    name = "evaluate_dynamics"
    title = "evaluate_dynamics"
    Config = Config


register(Kind())
