"""Job kind `train_dynamics` (placeholder until wired to models/)."""

from __future__ import annotations

from backend.jobs.kinds import JobConfig, JobKind, register


class Config(JobConfig):
    """Config of a train_dynamics job."""


class Kind(JobKind):
    name = "train_dynamics"
    title = "train_dynamics"
    Config = Config


register(Kind())
