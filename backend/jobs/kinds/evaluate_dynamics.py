"""``evaluate_dynamics``: open-loop rollouts of a dynamics model on held-out demonstrations.

As the paper's appendix "Evaluating data and model quality": condition the model on the first
``context`` frames of each trajectory, predict ``horizon`` frames from the recorded actions
alone, and compare with the truth. Writes an image strip (truth above prediction), an H.264
video and the MSE against prediction horizon; stores them as artifacts and records an
evaluation of kind ``dynamics`` whose metrics hold the curve and the artifact hashes.
"""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import Field
from sqlalchemy.orm import Session

from backend.jobs.context import JobContext, PromoteContext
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


class EvaluateDynamicsConfig(JobConfig):
    """Which model, on which trajectories, how far ahead."""

    preset: Literal["tiny", "small", "paper"] = Field("small", description="Size of the check.")
    model_id: int | None = Field(None, ge=1, description="Dynamics model to check (required).")
    dataset_id: int | None = Field(
        None, ge=1, description="Dataset to roll out on (default: the model's own dataset)."
    )
    split: Literal["test", "train"] = Field("test", description="Which side of the dataset.")
    rollouts: int = Field(8, ge=1, le=512, description="Trajectories rolled out (at most).")
    horizon: int = Field(50, ge=1, le=900, description="Predicted steps per rollout.")
    context: int = Field(1, ge=1, le=100, description="Real frames the model starts from.")
    device: Device = Field("auto", description="'auto' (CUDA if present), 'cpu' or 'cuda'.")


class EvaluateDynamics(JobKind):
    name = "evaluate_dynamics"
    title = "Check a dynamics model: open-loop rollouts against the truth"
    Config = EvaluateDynamicsConfig
    outputs = """
        - An `evaluations` row of kind `dynamics` for the model: `metrics` =
          `{"mse_per_pixel_mean", "mse_per_pixel_last", "mse_per_pixel": [per step],
          "rollouts", "artifacts": {"strip_png", "video_mp4", "mse_png", "mse_json"}}` (the
          artifacts are content hashes: `GET /api/v1/artifacts/{hash}`).
        - `job.result`: `{"evaluation_id", "metrics", "artifacts"}`.
    """
    presets = {
        "tiny": {"rollouts": 2, "horizon": 10},
        "small": {"rollouts": 8, "horizon": 50},
        "paper": {"rollouts": 16, "horizon": 300},  # the appendix shows 300-step rollouts
    }

    def check(self, config: EvaluateDynamicsConfig) -> None:
        if config.model_id is None:
            raise invalid("model_id", "required")

    def check_references(self, session: Session, config: EvaluateDynamicsConfig) -> None:
        check_model(session, config.model_id, ("dynamics",), "model_id")
        if config.dataset_id is not None:
            check_dataset(session, config.dataset_id)

    def run(self, config: EvaluateDynamicsConfig, ctx: JobContext) -> dict[str, Any]:
        import torch

        from models import checkpoint, diagnostics
        from models.data import TrajectorySource

        assert config.model_id is not None
        service = Service.open(ctx)
        dataset_id = config.dataset_id or model_source_dataset(service, config.model_id)
        if dataset_id is None:
            raise ValueError("the model names no dataset; give dataset_id")
        export_dataset(service, dataset_id, ctx.inputs_dir / "dataset")
        source = TrajectorySource.from_dir(ctx.inputs_dir / "dataset" / config.split)
        needed = config.context - 1 + config.horizon
        trajectories = [t for t in (source[i] for i in range(len(source))) if t.steps >= needed]
        trajectories = trajectories[: config.rollouts]
        if not trajectories:
            raise ValueError(
                f"no {config.split} trajectory of dataset {dataset_id} has the {needed} steps "
                "this horizon needs; shorten it"
            )
        model_dir = materialize_model(service, config.model_id, ctx.inputs_dir / "model")
        device = (
            "cuda"
            if config.device == "cuda" or (config.device == "auto" and torch.cuda.is_available())
            else "cpu"
        )
        model = checkpoint.load_dynamics(model_dir, map_location=device)
        ctx.report({"step": 0, "total_steps": 1, "metrics": {}})
        rollouts = diagnostics.open_loop_rollouts(
            model, trajectories, config.horizon, config.context, device
        )
        out = ctx.out_dir
        every = max(1, config.horizon // 12)
        diagnostics.save_rollout_strip(rollouts, out / "rollouts.png", every=every)
        diagnostics.save_rollout_video(rollouts, out / "rollouts.mp4")
        curve = diagnostics.save_mse_curve(rollouts, out / "mse.json", out / "mse.png")
        metrics = {
            "mse_per_pixel_mean": float(sum(curve["mse_per_pixel"]) / len(curve["mse_per_pixel"])),
            "mse_per_pixel_last": float(curve["mse_per_pixel"][-1]),
            "rollouts": len(trajectories),
        }
        mse = metrics["mse_per_pixel_mean"]
        ctx.report({"step": 1, "total_steps": 1, "metrics": {"losses/mse": mse}})
        return {"metrics": metrics, "dataset_id": dataset_id}

    def promote(
        self,
        session: Session,
        config: EvaluateDynamicsConfig,
        result: dict[str, Any],
        ctx: PromoteContext,
    ) -> dict[str, Any]:
        from backend import crud
        from backend.artifacts import ArtifactStore

        store = ArtifactStore.from_settings(ctx.settings)
        out = ctx.out_dir
        artifacts = {
            name: store.put_file(out / file)
            for name, file in (
                ("strip_png", "rollouts.png"),
                ("video_mp4", "rollouts.mp4"),
                ("mse_png", "mse.png"),
                ("mse_json", "mse.json"),
            )
            if (out / file).exists()
        }
        curve = json.loads((out / "mse.json").read_text())
        metrics = {**result["metrics"], "mse_per_pixel": curve["mse_per_pixel"]}
        evaluation = crud.record_evaluation(
            session,
            kind="dynamics",
            metrics={**metrics, "artifacts": artifacts},
            model_id=config.model_id,
            config={**config.model_dump(mode="json"), "dataset_id": result.get("dataset_id")},
            job_id=ctx.job_id,
            created_by=ctx.created_by,
        )
        metrics = result["metrics"]
        return {"evaluation_id": evaluation.id, "metrics": metrics, "artifacts": artifacts}


register(EvaluateDynamics())
