"""Job kind `train_sparse_reward` (placeholder until wired to models/)."""

from __future__ import annotations

from backend.jobs.kinds import JobConfig, JobKind, register


class Config(JobConfig):
    """Config of a train_sparse_reward job."""


class Kind(JobKind):
    name = "train_sparse_reward"
    title = "train_sparse_reward"
    Config = Config


register(Kind())
