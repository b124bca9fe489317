"""``synthesize_queries``: imagine clips for people to sketch, and publish them as a round.

Runs ``models.synthesis.run`` with the chosen objective (``random`` for the first round;
``max_reward`` / ``min_reward`` / ``reward_uncertainty`` through a reward model later), from
start states drawn from a dataset's held-out demonstrations. On success one transaction opens
a query round (``store.clips.create_round``) and publishes every clip into the sketch queue
(``store.clips.publish_clips``) with its full provenance, so nobody sees a half-published round.
"""

from __future__ import annotations

import json
import math
from typing import Any, Literal

from pydantic import Field
from sqlalchemy.orm import Session

from backend.jobs.context import JobContext, PromoteContext, jsonable
from backend.jobs.kinds import JobConfig, JobKind, register
from backend.jobs.kinds._common import (
    Device,
    Service,
    check_dataset,
    check_model,
    export_dataset,
    invalid,
    materialize_model,
    model_source_dataset,
)
from models.vocabulary import Objective, PresetName


class SynthesizeQueriesConfig(JobConfig):
    """Which models, which objective, how many clips."""

    preset: PresetName = Field("small", description="Size of the round.")
    objective: Objective = Field("random", description="How the clips' actions are chosen.")
    dynamics_model_id: int | None = Field(None, ge=1, description="Dynamics model (required).")
    reward_model_id: int | None = Field(
        None, ge=1, description="Reward model or ensemble (required unless objective=random)."
    )
    dataset_id: int | None = Field(
        None,
        ge=1,
        description="Start states come from this dataset's test split (default: the dynamics "
        "model's dataset).",
    )
    num_queries: int = Field(100, ge=1, le=10_000, description="Clips to synthesise.")
    clip_frames: int = Field(50, ge=1, le=50, description="Frames per clip (sketch length).")
    batch_size: int = Field(16, ge=1, le=1024, description="Queries optimised together.")
    prefix_frames_min: int = Field(1, ge=1, description="Fewest real frames of a start state.")
    prefix_frames_max: int = Field(
        450,
        ge=1,
        description="Most real frames of a start state (drawn uniformly per batch; 450 is "
        "half an episode, so clips also start away from the spawn point, near hazards).",
    )
    near_hazard_share: float = Field(
        0.5,
        ge=0,
        le=1,
        description="objective=demonstration: share of the clips drawn among the segments "
        "where the demonstration came within near_hazard_distance of a hazard.",
    )
    near_hazard_distance: float = Field(
        0.5,
        gt=0,
        le=10,
        description="Metres of the recorded distance to a hazard that count as near, for "
        "objective=demonstration and start_near_hazard_share (0.5: the simulated sketcher's "
        "margin).",
    )
    start_near_hazard_share: float = Field(
        0.0,
        ge=0,
        le=1,
        description="Imagined objectives: share of the clips that start, each at its own "
        "moment, up to start_lead_frames frames before a demonstration came within "
        "near_hazard_distance of a hazard; above 0, every start state (these and the rest) "
        "comes from all the dataset's demonstrations, not only the held-out ones (not in the "
        "paper: 0 there).",
    )
    start_lead_frames: int = Field(
        10,
        ge=0,
        le=900,
        description="Most frames between a near-hazard start state and the moment the "
        "demonstration was near (drawn per clip from 0 up to it).",
    )
    optimiser_steps: int = Field(100, ge=0, le=100_000, description="Adam steps (not random).")
    learning_rate: float = Field(0.05, gt=0, le=10, description="Adam learning rate.")
    seed: int = Field(0, ge=0, description="Seeds start states and random sequences.")
    device: Device = Field("auto", description="'auto' (CUDA if present), 'cpu' or 'cuda'.")
    precision: Literal["auto", "float32", "bfloat16"] = Field(
        "auto", description="Autocast precision of the models."
    )
    sketches_wanted: int | None = Field(
        None, ge=1, le=100, description="Sketches per clip (default: the service setting)."
    )
    notes: str = Field("", max_length=2000, description="Notes on the round.")


OPTIMISED = ("max_reward", "min_reward", "reward_uncertainty")
"""The objectives optimised through a reward model."""


def total_steps(config: SynthesizeQueriesConfig) -> int:
    """The steps ``models.synthesis.run`` reports: batches x (optimiser steps + 1)."""
    if config.objective == "demonstration":
        return 1
    steps = 0 if config.objective == "random" else config.optimiser_steps
    return math.ceil(config.num_queries / config.batch_size) * (steps + 1)


class SynthesizeQueries(JobKind):
    name = "synthesize_queries"
    title = "Synthesise query clips and publish them to the sketch queue"
    Config = SynthesizeQueriesConfig
    outputs = """
        - A `query_rounds` row (objective, the model ids, `job_id`) and its clips, published
          to the sketch queue in the same transaction (`store.clips.publish_clips`). Each clip holds
          `clip_frames` predicted frames (artifact) and its provenance: the models' weight
          hashes, the start state (demonstration id, prefix length, `near_hazard` when it
          was started near one), seed, batch,
          optimiser settings, objective values before and after, and the actions.
        - `job.result`: `{"round_id", "clips", "clip_ids"}`.
        - Working folder `out/`: `config.json`, `queries.json`, `queries/<id>.npz|json`
          (the files of `models.synthesis.run`).
    """
    presets = {
        "tiny": {"num_queries": 4, "batch_size": 4, "optimiser_steps": 3, "prefix_frames_max": 5},
        "small": {"num_queries": 100, "optimiser_steps": 50},
        "paper": {"num_queries": 500, "optimiser_steps": 100},  # round 1: 500 random clips
    }

    def check(self, config: SynthesizeQueriesConfig) -> None:
        if config.dynamics_model_id is None:
            raise invalid("dynamics_model_id", "required")
        if config.objective in OPTIMISED and config.reward_model_id is None:
            raise invalid("reward_model_id", f"required for objective {config.objective!r}")
        if config.prefix_frames_min > config.prefix_frames_max:
            raise invalid("prefix_frames_min", "must not exceed prefix_frames_max")

    def check_references(self, session: Session, config: SynthesizeQueriesConfig) -> None:
        check_model(session, config.dynamics_model_id, ("dynamics",), "dynamics_model_id")
        if config.reward_model_id is not None:
            check_model(session, config.reward_model_id, ("reward",), "reward_model_id")
        if config.dataset_id is not None:
            check_dataset(session, config.dataset_id)

    def _synthesis_config(self, config: SynthesizeQueriesConfig) -> Any:
        from models.synthesis import SynthesisConfig

        return SynthesisConfig(
            objective=config.objective,
            num_queries=config.num_queries,
            clip_frames=config.clip_frames,
            batch_size=config.batch_size,
            prefix_frames_min=config.prefix_frames_min,
            prefix_frames_max=config.prefix_frames_max,
            optimiser_steps=config.optimiser_steps if config.objective in OPTIMISED else 0,
            near_hazard_share=config.near_hazard_share,
            near_hazard_distance=config.near_hazard_distance,
            start_near_hazard_share=config.start_near_hazard_share,
            start_lead_frames=config.start_lead_frames,
            learning_rate=config.learning_rate,
            seed=config.seed,
            device=config.device,
            precision=config.precision,
        )

    def run(self, config: SynthesizeQueriesConfig, ctx: JobContext) -> dict[str, Any]:
        from models import synthesis

        assert config.dynamics_model_id is not None
        # The total up front (models.synthesis.run counts batches x (steps + 1)): the pages
        # show "0 of N" while the inputs are exported instead of a step count of nothing.
        ctx.report({"step": 0, "total_steps": total_steps(config), "metrics": {}})
        service = Service.open(ctx)
        dataset_id = config.dataset_id or model_source_dataset(service, config.dynamics_model_id)
        if dataset_id is None:
            raise ValueError("the dynamics model names no dataset; give dataset_id")
        counts = export_dataset(service, dataset_id, ctx.inputs_dir / "dataset")
        split = "test" if counts["test"] else "train"
        dynamics_dir = materialize_model(
            service, config.dynamics_model_id, ctx.inputs_dir / "dynamics"
        )
        reward_dir = None
        if config.reward_model_id is not None and config.objective in OPTIMISED:
            reward_dir = materialize_model(
                service, config.reward_model_id, ctx.inputs_dir / "reward"
            )
        start_states: list = sorted((ctx.inputs_dir / "dataset" / split).glob("*.npz"))
        if config.objective == "demonstration" or config.start_near_hazard_share:
            # Real segments, or start states near hazards: from every demonstration (the
            # held-out ones alone hardly come near; the paper starts the learned simulator
            # from "an arbitrary state sampled from the dataset of exploration trajectories").
            split = "train+test"
            start_states = sorted((ctx.inputs_dir / "dataset").glob("*/*.npz"))
        queries = synthesis.run(
            self._synthesis_config(config),
            dynamics_dir=dynamics_dir,
            reward_dir=reward_dir,
            start_states=start_states,
            out_dir=ctx.out_dir,
            callback=ctx.report,
        )
        return {"queries": len(queries), "dataset_id": dataset_id, "start_split": split}

    def promote(
        self,
        session: Session,
        config: SynthesizeQueriesConfig,
        result: dict[str, Any],
        ctx: PromoteContext,
    ) -> dict[str, Any]:
        import numpy as np

        from backend.artifacts import ArtifactStore
        from backend.store.clips import ClipSpec, create_round, publish_clips

        store = ArtifactStore.from_settings(ctx.settings)
        index = json.loads((ctx.out_dir / "queries.json").read_text())
        model_ids = [config.dynamics_model_id]
        if config.reward_model_id is not None and config.objective in OPTIMISED:
            model_ids.append(config.reward_model_id)
        round_ = create_round(
            session,
            objective=config.objective,
            n_clips=len(index),
            model_ids=model_ids,
            notes=config.notes,
            job_id=ctx.job_id,
            created_by=ctx.created_by,
        )
        clips = []
        for entry in index:
            with np.load(ctx.out_dir / entry["npz"]) as z:
                frames = z["frames"]
                actions = z["actions"]
            provenance = json.loads((ctx.out_dir / entry["provenance"]).read_text())
            provenance.update(
                job_id=ctx.job_id,
                dataset_id=result.get("dataset_id"),
                actions=np.asarray(actions, dtype=float).round(6).tolist(),
            )
            clips.append(
                ClipSpec(
                    frames_artifact=store.put_frames(frames),
                    length=len(frames),
                    provenance=jsonable(provenance),
                    sketches_wanted=config.sketches_wanted,
                )
            )
        rows = publish_clips(session, round_id=round_.id, clips=clips, created_by=ctx.created_by)
        return {"round_id": round_.id, "clips": len(rows), "clip_ids": [c.id for c in rows]}


register(SynthesizeQueries())
