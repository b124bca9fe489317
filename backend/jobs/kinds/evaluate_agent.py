"""Job kind `evaluate_agent` (placeholder until wired to models/)."""

from __future__ import annotations

from backend.jobs.kinds import JobConfig, JobKind, register


class Config(JobConfig):
    """Config of a evaluate_agent job."""


class Kind(JobKind):
    name = "evaluate_agent"
    title = "evaluate_agent"
    Config = Config


register(Kind())
