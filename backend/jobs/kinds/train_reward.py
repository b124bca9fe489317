"""Job kind `train_reward` (placeholder until wired to models/)."""

from __future__ import annotations

from backend.jobs.kinds import JobConfig, JobKind, register


class Config(JobConfig):
    """Config of a train_reward job."""


class Kind(JobKind):
    name = "train_reward"
    title = "train_reward"
    Config = Config


register(Kind())
