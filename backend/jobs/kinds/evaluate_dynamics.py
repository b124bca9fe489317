"""``evaluate_dynamics``: open-loop rollouts of a dynamics model on held-out demonstrations.

As the paper's appendix "Evaluating data and model quality": condition the model on
``context`` frames of each trajectory (at seeded random offsets, or at the reset frame),
predict ``horizon`` frames from the recorded actions alone, and compare with the truth. Writes
an image strip (truth above prediction), an H.264 video, the MSE against prediction horizon and
the object metric beside the copy-last-frame baseline (``models.objects``: object IoU, recall,
precision and entering-view recall per horizon, ground truth from the arena's segmentation by
replaying each demonstration), and ``rollouts.npz`` for one's own metric; stores them as
artifacts and records an evaluation of kind ``dynamics`` whose metrics hold the curve, the
object metric and the artifact hashes.
"""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import Field
from sqlalchemy.orm import Session

from backend.jobs.context import JobContext, PromoteContext
from backend.jobs.kinds import JobConfig, register
from backend.jobs.kinds._common import (
    Device,
    EvaluationKind,
    Service,
    check_dataset,
    check_model,
    export_dataset,
    invalid,
    materialize_model,
    model_source_dataset,
)
from models.vocabulary import PresetName


class EvaluateDynamicsConfig(JobConfig):
    """Which model, on which trajectories, how far ahead."""

    preset: PresetName = Field("small", description="Size of the check.")
    model_id: int | None = Field(None, ge=1, description="Dynamics model to check (required).")
    dataset_id: int | None = Field(
        None, ge=1, description="Dataset to roll out on (default: the model's own dataset)."
    )
    split: Literal["test", "train"] = Field("test", description="Which side of the dataset.")
    rollouts: int = Field(
        8, ge=1, le=512, description="Rollouts (windows), spread over the trajectories."
    )
    horizon: int = Field(50, ge=1, le=900, description="Predicted steps per rollout.")
    context: int = Field(10, ge=1, le=100, description="Real frames the model starts from.")
    offsets: Literal["random", "start"] = Field(
        "random",
        description="Where rollouts start: seeded random offsets in the trajectories, or at "
        "each trajectory's reset frame.",
    )
    seed: int = Field(0, ge=0, description="Seeds the random offsets.")
    device: Device = Field("auto", description="'auto' (CUDA if present), 'cpu' or 'cuda'.")


class EvaluateDynamics(EvaluationKind):
    name = "evaluate_dynamics"
    title = "Check a dynamics model: open-loop rollouts against the truth"
    Config = EvaluateDynamicsConfig
    outputs = """
        - An `evaluations` row of kind `dynamics` for the model: `metrics` =
          `{"mse_per_pixel_mean", "mse_per_pixel_last", "mse_per_pixel": [per step],
          "rollouts", "objects": {"horizons", "model": [per horizon: mse, iou, precision,
          recall, entering_recall, new_pixel_recall, ...], "copy": [the same for copying the
          last observed frame], "ground_truth": "segmentation" | "detector", ...},
          "artifacts": {"strip_png", "video_mp4", "mse_png", "mse_json", "rollouts_npz",
          "objects_json"}}` (the artifacts are content hashes: `GET /api/v1/artifacts/{hash}`).
        - `job.result`: `{"evaluation_id", "metrics", "artifacts"}`.
    """
    presets = {
        "tiny": {"rollouts": 2, "horizon": 10},
        "small": {"rollouts": 8, "horizon": 50},
        "paper": {"rollouts": 16, "horizon": 300},  # the appendix shows 300-step rollouts
    }

    evaluation_kind = "dynamics"
    files = (
        ("strip_png", "rollouts.png"),
        ("video_mp4", "rollouts.mp4"),
        ("mse_png", "mse.png"),
        ("mse_json", "mse.json"),
        ("rollouts_npz", "rollouts.npz"),
        ("objects_json", "objects.json"),
    )
    result_keys = ("metrics",)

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
        if config.offsets == "start":
            windows = [(t, 0) for t in trajectories[: config.rollouts]]
        else:
            windows = diagnostics.rollout_windows(
                trajectories, config.rollouts, config.context, config.horizon, config.seed
            )
        ctx.report({"step": 0, "total_steps": 2, "metrics": {}})
        rollouts = diagnostics.open_loop_rollouts(
            model,
            [t for t, _ in windows],
            config.horizon,
            config.context,
            device,
            offsets=[o for _, o in windows],
        )
        ctx.report({"step": 1, "total_steps": 2, "metrics": {}})
        objects = diagnostics.object_report(rollouts, trajectories)
        out = ctx.out_dir
        every = max(1, config.horizon // 12)
        shown = rollouts.head(8)  # the strip and the video show the first few
        diagnostics.save_rollout_strip(shown, out / "rollouts.png", every=every)
        diagnostics.save_rollout_video(shown, out / "rollouts.mp4")
        curve = diagnostics.save_mse_curve(rollouts, out / "mse.json", out / "mse.png")
        rollouts.save_npz(out / "rollouts.npz")
        (out / "objects.json").write_text(json.dumps(objects.to_dict()))
        metrics = {
            "mse_per_pixel_mean": float(sum(curve["mse_per_pixel"]) / len(curve["mse_per_pixel"])),
            "mse_per_pixel_last": float(curve["mse_per_pixel"][-1]),
            "rollouts": len(windows),
            "objects": objects.to_dict(),
        }
        mse = metrics["mse_per_pixel_mean"]
        ctx.report({"step": 2, "total_steps": 2, "metrics": {"losses/mse": mse}})
        return {"metrics": metrics, "dataset_id": dataset_id}

    def evaluation(
        self, config: EvaluateDynamicsConfig, result: dict[str, Any], ctx: PromoteContext
    ) -> dict[str, Any]:
        curve = json.loads((ctx.out_dir / "mse.json").read_text())
        return {
            "metrics": {**result["metrics"], "mse_per_pixel": curve["mse_per_pixel"]},
            "model_id": config.model_id,
            "config": {**config.model_dump(mode="json"), "dataset_id": result.get("dataset_id")},
        }


register(EvaluateDynamics())
