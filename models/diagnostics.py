"""Checks of trained models for the dashboard and for people (appendix "Evaluating data and
model quality"): open-loop rollouts of the dynamics model on held-out trajectories (ground
truth above prediction, as a PNG strip and an H.264 MP4) with MSE against prediction horizon,
and reward-model checks (test loss per group, predicted-vs-sketched scatter, sketches ranked
by training loss to find mis-sketched clips).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.data import GROUPS, SketchSource, Trajectory
from models.dynamics import DynamicsModel
from models.frames import HEIGHT, WIDTH, to_tensor, to_uint8

# -- dynamics ------------------------------------------------------------------------------


@dataclass
class Rollouts:
    """Open-loop predictions next to the truth."""

    ground_truth: np.ndarray
    """uint8 (N, K+1, 72, 96, 3): the last observed frame, then the K true next frames."""
    predicted: np.ndarray
    """uint8 (N, K+1, 72, 96, 3): the same last observed frame, then the K predicted frames."""
    mse_per_step: np.ndarray
    """(K,) per-pixel MSE (frames in [0, 1]) after 1..K actions, mean over rollouts."""
    trajectory_ids: list[str]
    """Which trajectory each rollout came from."""

    @property
    def sse_per_step(self) -> np.ndarray:
        """(K,) squared error summed over pixels (the training loss's unit)."""
        return self.mse_per_step * 3 * HEIGHT * WIDTH


def open_loop_rollouts(
    model: DynamicsModel,
    trajectories: list[Trajectory],
    horizon: int,
    context: int = 1,
    device: torch.device | str = "cpu",
) -> Rollouts:
    """Condition on the first ``context`` frames (and the actions between them) of each
    trajectory, then predict ``horizon`` frames from its recorded actions alone."""
    usable = [t for t in trajectories if t.steps >= context - 1 + horizon]
    if not usable:
        raise ValueError(
            f"no trajectory has the {context - 1 + horizon} steps a {horizon}-step rollout after "
            f"{context} context frames needs; shorten the horizon"
        )
    obs = to_tensor(np.stack([t.frames[:context] for t in usable]), device)
    past = torch.as_tensor(np.stack([t.actions[: context - 1] for t in usable]), device=device)
    future = torch.as_tensor(
        np.stack([t.actions[context - 1 : context - 1 + horizon] for t in usable]), device=device
    )
    model = model.to(device)
    was = model.training
    model.eval()
    with torch.no_grad():
        pred = model.imagine(obs, past, future)  # (N, K, 3, H, W)
    model.train(was)
    truth = to_tensor(np.stack([t.frames[context : context + horizon] for t in usable]), device)
    mse = (pred.float() - truth).pow(2).mean(dim=(0, 2, 3, 4)).cpu().numpy()
    last = np.stack([t.frames[context - 1] for t in usable])[:, None]
    return Rollouts(
        ground_truth=np.concatenate([last, to_uint8(truth)], axis=1),
        predicted=np.concatenate([last, to_uint8(pred)], axis=1),
        mse_per_step=mse,
        trajectory_ids=[t.id for t in usable],
    )


def rollout_strip(rollouts: Rollouts, every: int = 1, max_columns: int = 12) -> np.ndarray:
    """uint8 image: for each rollout a ground-truth row above a prediction row, columns at
    steps 0, every, 2*every, ... (step 0 is the conditioning frame)."""
    k = rollouts.ground_truth.shape[1]
    cols = list(range(0, k, max(every, 1)))[:max_columns]
    rows = []
    for gt, pr in zip(rollouts.ground_truth, rollouts.predicted, strict=True):
        rows.append(np.concatenate(list(gt[cols]), axis=1))
        rows.append(np.concatenate(list(pr[cols]), axis=1))
        rows.append(np.full((4, rows[-1].shape[1], 3), 255, np.uint8))  # gap between pairs
    return np.concatenate(rows[:-1], axis=0)


def save_rollout_strip(rollouts: Rollouts, path: str | Path, every: int = 1) -> Path:
    """Write :func:`rollout_strip` as PNG."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rollout_strip(rollouts, every)).save(path)
    return path


def save_video(frames: np.ndarray, path: str | Path, fps: int = 15) -> Path:
    """Write uint8 (N, H, W, 3) frames as H.264 MP4 (yuv420p, faststart; odd sizes padded to
    even), which browsers play."""
    import av

    frames = np.asarray(frames, np.uint8)
    n, h, w, _ = frames.shape
    ph, pw = h + h % 2, w + w % 2
    if (ph, pw) != (h, w):
        frames = np.pad(frames, ((0, 0), (0, ph - h), (0, pw - w), (0, 0)))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w", options={"movflags": "+faststart"}) as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = pw, ph, "yuv420p"
        stream.options = {"crf": "18"}
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def save_rollout_video(rollouts: Rollouts, path: str | Path, fps: int = 15) -> Path:
    """MP4 whose frame t shows, side by side for each rollout, truth (top) above prediction."""
    pairs = np.concatenate([rollouts.ground_truth, rollouts.predicted], axis=2)  # (N, K, 2H, W, 3)
    tiled = np.concatenate(list(pairs), axis=2)  # (K, 2H, N*W, 3)
    return save_video(tiled, path, fps)


def save_mse_curve(rollouts: Rollouts, json_path: str | Path, png_path: str | Path | None) -> dict:
    """Per-step MSE against prediction horizon as JSON (and a PNG plot)."""
    data = {
        "horizon": list(range(1, len(rollouts.mse_per_step) + 1)),
        "mse_per_pixel": [float(x) for x in rollouts.mse_per_step],
        "sse_per_frame": [float(x) for x in rollouts.sse_per_step],
        "trajectory_ids": rollouts.trajectory_ids,
    }
    Path(json_path).parent.mkdir(parents=True, exist_ok=True)
    Path(json_path).write_text(json.dumps(data, indent=2))
    if png_path is not None:
        _plot(
            png_path,
            lambda ax: (
                ax.plot(data["horizon"], data["mse_per_pixel"]),
                ax.set_xlabel("steps after the last observed frame"),
                ax.set_ylabel("MSE per pixel"),
                ax.set_title("open-loop prediction error"),
            ),
        )
    return data


def _plot(path: str | Path, draw) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4), dpi=100)
    draw(ax)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


# -- reward --------------------------------------------------------------------------------


def predict_rewards(
    model: torch.nn.Module,
    sketches: SketchSource,
    device: torch.device | str = "cpu",
    batch: int = 256,
) -> tuple[np.ndarray, np.ndarray]:
    """(mean (N,), std (N,)) predictions for every sketched frame; a single reward model has
    std 0. Runs in eval mode."""
    model = model.to(device)
    was = model.training
    model.eval()
    means, stds = [], []
    with torch.no_grad():
        for i in range(0, len(sketches), batch):
            x = to_tensor(sketches.frames[i : i + batch], device)
            if hasattr(model, "predict"):
                m, s = model.predict(x)
            else:
                m = model(x)
                s = torch.zeros_like(m)
            means.append(m.float().cpu().numpy())
            stds.append(s.float().cpu().numpy())
    model.train(was)
    return np.concatenate(means), np.concatenate(stds)


def reward_group_losses(
    model: torch.nn.Module, sketches: SketchSource, device: torch.device | str = "cpu"
) -> dict[str, Any]:
    """MSE of the (mean) prediction per group, their mean, and the group sizes."""
    mean, _ = predict_rewards(model, sketches, device)
    sq = (mean - sketches.values) ** 2
    out: dict[str, Any] = {"groups": {}}
    for g, name in enumerate(GROUPS):
        sel = sketches.groups == g
        out["groups"][name] = {
            "loss": float(sq[sel].mean()) if sel.any() else None,
            "count": int(sel.sum()),
        }
    losses = [v["loss"] for v in out["groups"].values() if v["loss"] is not None]
    out["loss"] = float(np.mean(losses)) if losses else None
    return out


def reward_scatter(
    model: torch.nn.Module,
    sketches: SketchSource,
    png_path: str | Path | None,
    json_path: str | Path | None,
    device: torch.device | str = "cpu",
) -> list[dict[str, Any]]:
    """Predicted against sketched value for every frame: PNG scatter and JSON points
    ``{"value", "predicted", "std", "group", "sketch_id"}``."""
    mean, std = predict_rewards(model, sketches, device)
    points = [
        {
            "value": float(v),
            "predicted": float(m),
            "std": float(s),
            "group": GROUPS[g],
            "sketch_id": str(i),
        }
        for v, m, s, g, i in zip(
            sketches.values, mean, std, sketches.groups, sketches.sketch_ids, strict=True
        )
    ]
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(points))
    if png_path is not None:

        def draw(ax):
            for g, name in enumerate(GROUPS):
                sel = sketches.groups == g
                ax.scatter(sketches.values[sel], mean[sel], s=6, alpha=0.5, label=name)
            ax.plot([-1, 1], [-1, 1], "k--", lw=1)
            ax.set_xlabel("sketched value")
            ax.set_ylabel("predicted reward")
            ax.legend()

        _plot(png_path, draw)
    return points


def rank_sketches_by_loss(
    model: torch.nn.Module, sketches: SketchSource, device: torch.device | str = "cpu"
) -> list[dict[str, Any]]:
    """Sketches ordered by the model's MSE on their timesteps, worst first (appendix "Ranking
    by loss"): ``[{"sketch_id", "loss", "timesteps"}, ...]``. Pass the training sketches."""
    mean, _ = predict_rewards(model, sketches, device)
    sq = (mean - sketches.values) ** 2
    ranking = []
    for sid in np.unique(sketches.sketch_ids):
        sel = sketches.sketch_ids == sid
        ranking.append(
            {"sketch_id": str(sid), "loss": float(sq[sel].mean()), "timesteps": int(sel.sum())}
        )
    ranking.sort(key=lambda r: r["loss"], reverse=True)
    return ranking
