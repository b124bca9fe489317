"""``train_reward``: fit the reward-model ensemble (several seeds) on people's sketches.

Exports the sketches of the chosen query rounds (all sketches by default) in the schema of
``models.data`` (every sketched timestep with the frame shown), then runs
``models.train_reward.train``: ``num_seeds`` members, each checkpointed under
``out/model/member_<i>`` so a new attempt resumes each member where it stopped. On success the
ensemble goes to the registry as a ``reward`` model (``source_sketches`` names the rounds and
the sketch count).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pydantic import Field
from sqlalchemy.orm import Session

from backend.jobs.context import JobContext
from backend.jobs.kinds import JobConfig, register
from backend.jobs.kinds._common import (
    Device,
    TrainingKind,
    check_rounds,
    sketch_rows,
)
from models.vocabulary import PresetName

KNOBS = ("num_seeds", "total_steps", "batch_size", "lr", "test_fraction", "checkpoint_every")


class TrainRewardConfig(JobConfig):
    """Which sketches, how many seeds, how long; unset numbers come from the preset."""

    preset: PresetName = Field("small", description="Model size and budget (models.presets).")
    round_ids: list[int] | None = Field(
        None, max_length=100, description="Query rounds whose sketches to use (None: all)."
    )
    min_sketches: int = Field(1, ge=1, description="Refuse to train on fewer sketches.")
    sketch_fraction: float = Field(
        1.0,
        gt=0,
        le=1,
        description="Share of the rounds' sketches to train on: a random subset drawn with "
        "`seed` (for scaling studies; 1 = all).",
    )
    seed: int = Field(0, ge=0, description="Seed of member 0 (member i uses seed + i).")
    num_seeds: int | None = Field(None, ge=1, le=32, description="Ensemble members (seeds).")
    total_steps: int | None = Field(None, ge=1, description="Optimiser steps per member.")
    batch_size: int | None = Field(None, ge=1, description="Timesteps per batch.")
    lr: float | None = Field(None, gt=0, le=1, description="AdamW learning rate.")
    test_fraction: float | None = Field(
        None, ge=0, lt=1, description="Share of each group held out for the test loss."
    )
    checkpoint_every: int | None = Field(None, ge=1, description="Steps between checkpoints.")
    device: Device = Field("auto", description="'auto' (CUDA if present), 'cpu' or 'cuda'.")
    num_threads: int = Field(0, ge=0, le=256, description="CPU threads (0: PyTorch's default).")
    name: str = Field("", max_length=128, description="Name in the model registry.")
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="Any other field of models.train_reward.RewardTrainConfig (nested dicts "
        "allowed).",
    )


def _subset(rows: list[Any], fraction: float, seed: int) -> list[Any]:
    """A seeded random share of the (sketch, clip) rows, at least one, in their order."""
    import numpy as np

    keep = max(1, round(fraction * len(rows)))
    chosen = np.random.default_rng(seed).choice(len(rows), size=min(keep, len(rows)), replace=False)
    return [rows[i] for i in sorted(chosen)]


def across_members(report: Callable[[dict[str, Any]], None]) -> Callable[[dict[str, Any]], None]:
    """The members' progress events as one run: member ``i``'s step ``s`` (of ``n`` steps
    each) becomes step ``i * n + s`` of ``num_members * n``.

    Each member's reporter counts from 0 and the job's metric history keeps one point per
    step, so without this the bar restarted for every member and each member's points
    replaced the one before's. The API reads the member back from the step and the stored
    config's ``num_seeds`` (``TrainReward.parts``).
    """

    def forward(event: dict[str, Any]) -> None:
        per = event.get("total_steps")
        if per is None or "member" not in event:
            report(event)
            return
        member, members = int(event["member"]), int(event.get("num_members") or 1)
        report(
            {
                "step": member * int(per) + int(event.get("step", 0)),
                "total_steps": members * int(per),
                "metrics": event.get("metrics") or {},
            }
        )

    return forward


class TrainReward(TrainingKind):
    name = "train_reward"
    title = "Train the reward-model ensemble on sketches"
    Config = TrainRewardConfig
    outputs = """
        - A `models` row of kind `reward`: the ensemble folder (`ensemble.json` and
          `member_<i>/`), `source_sketches` = `{"round_ids", "sketches", "last_sketch_id"}`,
          `metrics` = the members' mean final metrics plus each member's.
        - `job.result`: `{"model_id", "metrics", "sketches"}`.
        - Working folder `inputs/sketches.npz` (the export trained on) and `out/model`.
    """
    preset_part = "reward_train"
    knobs = KNOBS
    model_kind = "reward"
    model_name = "reward ensemble"
    result_keys = ("sketches",)

    def parts(self, config: dict[str, Any]) -> tuple[str, int] | None:
        members = config.get("num_seeds")
        return ("member", int(members)) if members and int(members) > 1 else None

    def check_references(self, session: Session, config: TrainRewardConfig) -> None:
        check_rounds(session, config.round_ids)

    def run(self, config: TrainRewardConfig, ctx: JobContext) -> dict[str, Any]:
        from backend.artifacts import ArtifactStore
        from backend.exports import write_sketches_npz
        from models import train_reward
        from models.data import SketchSource

        store = ArtifactStore.from_settings(ctx.settings)
        path = ctx.inputs_dir / "sketches.npz"
        with ctx.sessionmaker()() as session:
            rows = sketch_rows(session, config.round_ids)
            if config.sketch_fraction < 1:
                rows = _subset(rows, config.sketch_fraction, config.seed)
            if len(rows) < config.min_sketches:
                raise ValueError(
                    f"{len(rows)} sketches in rounds {config.round_ids or 'all'}; this job "
                    f"needs at least {config.min_sketches}"
                )
            if not path.exists():  # an earlier attempt's export is the same data
                tmp = path.with_suffix(".tmp.npz")
                write_sketches_npz(store, rows, tmp)
                tmp.replace(path)
            sketch_ids = [s.id for s, _ in rows]
        ctx.log(f"{len(sketch_ids)} sketches from rounds {config.round_ids or 'all'}")
        metrics = self._fit(
            train_reward.train,
            self._train_config(config),
            ctx,
            train=SketchSource.from_files([path]),
            callback=across_members(ctx.report),
        )
        return {"metrics": metrics, "sketches": len(sketch_ids), "last_sketch_id": sketch_ids[-1]}

    def sources(self, config: TrainRewardConfig, result: dict[str, Any]) -> dict[str, Any]:
        return {
            "source_sketches": {
                "round_ids": config.round_ids,
                "sketches": result.get("sketches"),
                "last_sketch_id": result.get("last_sketch_id"),
            }
        }


register(TrainReward())
