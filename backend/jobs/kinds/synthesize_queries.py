"""Job kind `synthesize_queries` (placeholder until wired to models/)."""

from __future__ import annotations

from backend.jobs.kinds import JobConfig, JobKind, register


class Config(JobConfig):
    """Config of a synthesize_queries job."""


class Kind(JobKind):
    name = "synthesize_queries"
    title = "synthesize_queries"
    Config = Config


register(Kind())
