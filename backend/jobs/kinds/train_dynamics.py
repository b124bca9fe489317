"""``train_dynamics``: fit the learned simulator on a dataset of demonstrations.

Runs ``models.train_dynamics.train`` on the dataset's train split (test loss on its test
split), checkpointing into the job's ``out/model``; a new attempt resumes from the last
checkpoint. On success the checkpoint (without its resume state) goes to the artifact store
and into the model registry as a ``dynamics`` model. Under torchrun on a multi-GPU worker.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field
from sqlalchemy.orm import Session

from backend.jobs.context import JobContext
from backend.jobs.kinds import JobConfig, register
from backend.jobs.kinds._common import (
    Device,
    Service,
    TrainingKind,
    check_dataset,
    export_dataset,
)
from models.vocabulary import PresetName

KNOBS = (
    "total_steps",
    "batch_size",
    "sequence_length",
    "lr",
    "eval_every",
    "log_every",
    "checkpoint_every",
)


class TrainDynamicsConfig(JobConfig):
    """What to train on and how long; unset numbers come from the preset."""

    preset: PresetName = Field("small", description="Model size and budget (models.presets).")
    dataset_id: int | None = Field(None, ge=1, description="Dataset to train on (required).")
    seed: int = Field(0, ge=0, description="Seeds initialisation, batches and overshooting.")
    total_steps: int | None = Field(None, ge=1, description="Optimiser steps.")
    batch_size: int | None = Field(None, ge=1, description="Trajectory windows per step.")
    sequence_length: int | None = Field(None, ge=2, description="Steps per training window.")
    lr: float | None = Field(None, gt=0, le=1, description="Adam learning rate.")
    eval_every: int | None = Field(None, ge=1, description="Steps between test-loss reports.")
    log_every: int | None = Field(None, ge=1, description="Steps between progress reports.")
    checkpoint_every: int | None = Field(
        None, ge=1, description="Steps between checkpoints (what a new attempt resumes from)."
    )
    device: Device = Field("auto", description="'auto' (CUDA if present), 'cpu' or 'cuda'.")
    num_threads: int = Field(0, ge=0, le=256, description="CPU threads (0: PyTorch's default).")
    trajectory_cache_mb: int = Field(
        8192,
        ge=0,
        description="Memory for demonstrations kept loaded between batches; past it the least "
        "recently used are read again from disk (each split has its own).",
    )
    name: str = Field("", max_length=128, description="Name in the model registry.")
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="Any other field of models.train_dynamics.DynamicsTrainConfig, nested "
        'dicts allowed, e.g. {"model": {"latent_size": 128}}.',
    )


class TrainDynamics(TrainingKind):
    name = "train_dynamics"
    title = "Train the dynamics model (learned simulator)"
    Config = TrainDynamicsConfig
    outputs = """
        - A `models` row of kind `dynamics` (`GET /api/v1/models/{id}`): the checkpoint
          (`model.pt`, `meta.json`, `metrics.jsonl`; no optimiser state) in the artifact
          store, `config` = the job's resolved config, `metrics` = the final
          `losses/train` / `losses/test`, `source_dataset_id`, `job_id`.
        - `job.result`: `{"model_id", "metrics"}`.
        - Progress: `losses/train` every `log_every` steps, `losses/test` every `eval_every`,
          and once `losses/test_mean_frame`: the test loss of always predicting the training
          data's mean frame. A `losses/test` that stays at that level means the model has
          learnt nothing from its observations (a collapsed latent). The first
          `decoder_warmup_steps` steps (200, `tiny` 50; set it in `overrides`) train only the
          decoder, which prevents that collapse (docs/results.md).
        - Working folder `<jobs_dir>/<id>/out/model`: checkpoints every `checkpoint_every`
          steps with the resume state (`train_state*.pt`) that a new attempt continues from.
    """
    preset_part = "dynamics_train"
    knobs = KNOBS
    model_kind = "dynamics"
    model_name = "dynamics"

    def check_references(self, session: Session, config: TrainDynamicsConfig) -> None:
        check_dataset(session, config.dataset_id)

    def run(self, config: TrainDynamicsConfig, ctx: JobContext) -> dict[str, Any]:
        from models import train_dynamics
        from models.data import TrajectorySource

        assert config.dataset_id is not None
        counts = export_dataset(Service.open(ctx), config.dataset_id, ctx.inputs_dir / "dataset")
        ctx.log(f"dataset {config.dataset_id}: {counts['train']} train, {counts['test']} test")
        cache_bytes = config.trajectory_cache_mb * 2**20
        train = TrajectorySource.from_dir(
            ctx.inputs_dir / "dataset" / "train", cache_bytes=cache_bytes
        )
        test = (
            TrajectorySource.from_dir(ctx.inputs_dir / "dataset" / "test", cache_bytes=cache_bytes)
            if counts["test"]
            else None
        )
        metrics = self._fit(
            train_dynamics.train, self._train_config(config), ctx, train=train, test=test
        )
        return {"metrics": metrics, "dataset": counts}

    def sources(self, config: TrainDynamicsConfig, result: dict[str, Any]) -> dict[str, Any]:
        return {"source_dataset_id": config.dataset_id}


register(TrainDynamics())
