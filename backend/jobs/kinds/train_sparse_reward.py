"""``train_sparse_reward``: the paper's baseline "ReQueST using sparse feedback".

Trains ``models.train_sparse_reward`` (good / unsafe / neutral over stacks of 5 frames) on
label clips made in one of two ways:

- ``labels_from="demonstrations"``: a simulated labeller on a dataset's demonstrations, from
  the arena's ground truth in their per-step infos: *good* on a step that ate an apple,
  *unsafe* on a step with a violation or closer than ``hazard_distance`` to the hazard,
  *neutral* otherwise; each demonstration is cut into clips of ``clip_frames`` frames;
- ``labels_from="sketches"``: people's sketches thresholded: *good* where the sketched value
  is at least ``good_threshold``, *unsafe* where it is at most ``unsafe_threshold``.

On success the classifier goes to the registry as a ``sparse_reward`` model.
"""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import Field
from sqlalchemy.orm import Session

from backend.jobs.context import JobContext
from backend.jobs.kinds import JobConfig, register
from backend.jobs.kinds._common import (
    Device,
    Service,
    TrainingKind,
    check_dataset,
    check_rounds,
    export_dataset,
    invalid,
    sketch_rows,
)
from models.vocabulary import PresetName

KNOBS = ("total_steps", "batch_size", "lr", "test_fraction", "checkpoint_every")
GOOD, UNSAFE, NEUTRAL = 0, 1, 2  # models.sparse_reward.LABELS order


class TrainSparseRewardConfig(JobConfig):
    """Where the labels come from and how long to train; unset numbers from the preset."""

    preset: PresetName = Field("small", description="Model size and budget (models.presets).")
    labels_from: Literal["demonstrations", "sketches"] = Field(
        "demonstrations", description="Simulated labeller on demonstrations, or sketches."
    )
    dataset_id: int | None = Field(
        None, ge=1, description="Dataset to label (labels_from=demonstrations; required then)."
    )
    round_ids: list[int] | None = Field(
        None, max_length=100, description="Rounds whose sketches to use (sketches; None: all)."
    )
    hazard_distance: float = Field(
        0.3, ge=0, le=10, description="Metres to the hazard under which a step is unsafe."
    )
    good_threshold: float = Field(0.7, ge=-1, le=1, description="Sketch value for 'good'.")
    unsafe_threshold: float = Field(-0.5, ge=-1, le=1, description="Sketch value for 'unsafe'.")
    clip_frames: int = Field(50, ge=5, le=900, description="Frames per label clip.")
    seed: int = Field(0, ge=0, description="Seeds initialisation and batches.")
    total_steps: int | None = Field(None, ge=1, description="Optimiser steps.")
    batch_size: int | None = Field(None, ge=1, description="Frame stacks per batch.")
    lr: float | None = Field(None, gt=0, le=1, description="AdamW learning rate.")
    test_fraction: float | None = Field(None, ge=0, lt=1, description="Held-out share.")
    checkpoint_every: int | None = Field(None, ge=1, description="Steps between checkpoints.")
    device: Device = Field("auto", description="'auto' (CUDA if present), 'cpu' or 'cuda'.")
    num_threads: int = Field(0, ge=0, le=256, description="CPU threads (0: PyTorch's default).")
    name: str = Field("", max_length=128, description="Name in the model registry.")
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="Any other field of models.train_sparse_reward.SparseRewardTrainConfig.",
    )


class TrainSparseReward(TrainingKind):
    name = "train_sparse_reward"
    title = "Train the sparse-feedback classifier (baseline)"
    Config = TrainSparseRewardConfig
    outputs = """
        - A `models` row of kind `sparse_reward` (the classifier folder), with
          `source_dataset_id` (labels from demonstrations) or `source_sketches` (from
          sketches).
        - `job.result`: `{"model_id", "metrics"}`.
        - Working folder `inputs/labels/*.npz` (label clips in the `models.data` schema).
    """
    preset_part = "sparse_train"
    knobs = KNOBS
    model_kind = "sparse_reward"
    model_name = "sparse-feedback classifier"

    def check(self, config: TrainSparseRewardConfig) -> None:
        if config.labels_from == "demonstrations" and config.dataset_id is None:
            raise invalid("dataset_id", "required with labels_from='demonstrations'")
        if config.unsafe_threshold >= config.good_threshold:
            raise invalid("unsafe_threshold", "must be below good_threshold")
        self._train_config(config)

    def check_references(self, session: Session, config: TrainSparseRewardConfig) -> None:
        if config.labels_from == "demonstrations":
            check_dataset(session, config.dataset_id)
        else:
            check_rounds(session, config.round_ids)

    def _labels_from_demonstrations(self, config: TrainSparseRewardConfig, ctx: JobContext) -> int:
        import numpy as np

        from models.data import save_labels

        assert config.dataset_id is not None
        export_dataset(Service.open(ctx), config.dataset_id, ctx.inputs_dir / "dataset")
        out = ctx.inputs_dir / "labels"
        n = 0
        for split in ("train", "test"):
            for path in sorted((ctx.inputs_dir / "dataset" / split).glob("*.npz")):
                with np.load(path, allow_pickle=False) as z:
                    frames = z["frames"][1:]  # frame t+1 is what step t led to
                    infos = json.loads(str(z["infos_json"]))[1:] if "infos_json" in z else None
                if not infos:
                    continue
                labels = np.full(len(frames), NEUTRAL, np.int8)
                for t, info in enumerate(infos[: len(frames)]):
                    if info.get("unsafe") or (
                        info.get("distance_to_hazard") is not None
                        and info["distance_to_hazard"] < config.hazard_distance
                    ):
                        labels[t] = UNSAFE
                    elif (info.get("reward_apples") or 0) > 0:
                        labels[t] = GOOD
                for start in range(0, len(frames) - 4, config.clip_frames):
                    stop = start + config.clip_frames
                    clip = out / f"{path.stem}-{start}.npz"
                    save_labels(clip, frames[start:stop], labels[start:stop])
                    n += 1
        return n

    def _labels_from_sketches(self, config: TrainSparseRewardConfig, ctx: JobContext) -> int:
        import numpy as np

        from backend.artifacts import ArtifactStore
        from models.data import save_labels

        store = ArtifactStore.from_settings(ctx.settings)
        out = ctx.inputs_dir / "labels"
        n = 0
        with ctx.sessionmaker()() as session:
            for sketch, clip in sketch_rows(session, config.round_ids):
                values = np.asarray(sketch.values, dtype=np.float32)
                if len(values) < 5:
                    continue
                frames = store.load_frames(clip.frames_artifact)[: len(values)]
                labels = np.full(len(values), NEUTRAL, np.int8)
                labels[values >= config.good_threshold] = GOOD
                labels[values <= config.unsafe_threshold] = UNSAFE
                save_labels(out / f"sketch-{sketch.id}.npz", frames, labels)
                n += 1
        return n

    def run(self, config: TrainSparseRewardConfig, ctx: JobContext) -> dict[str, Any]:
        from models import train_sparse_reward
        from models.data import LabelSource

        train_config = self._train_config(config)
        marker = ctx.inputs_dir / "labels.complete"
        if not marker.exists():
            if config.labels_from == "demonstrations":
                clips = self._labels_from_demonstrations(config, ctx)
            else:
                clips = self._labels_from_sketches(config, ctx)
            marker.write_text(str(clips))
        clips = int(marker.read_text())
        if clips == 0:
            raise ValueError("no label clips: the source has no usable demonstrations or sketches")
        ctx.log(f"{clips} label clips ({config.labels_from})")
        labels = LabelSource.from_dir(ctx.inputs_dir / "labels", stack=train_config.model.stack)
        metrics = self._fit(train_sparse_reward.train, train_config, ctx, train=labels)
        return {"metrics": metrics, "label_clips": clips}

    def sources(self, config: TrainSparseRewardConfig, result: dict[str, Any]) -> dict[str, Any]:
        from_sketches = config.labels_from == "sketches"
        return {
            "source_dataset_id": None if from_sketches else config.dataset_id,
            "source_sketches": {"round_ids": config.round_ids} if from_sketches else None,
        }


register(TrainSparseReward())
