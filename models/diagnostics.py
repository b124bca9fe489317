"""Checks of trained models for the dashboard and for people (appendix "Evaluating data and
model quality"): open-loop rollouts of the dynamics model on held-out trajectories (ground
truth above prediction, as a PNG strip and an H.264 MP4) with MSE against prediction horizon,
and reward-model checks (test loss per group, predicted-vs-sketched scatter, sketches ranked
by training loss to find mis-sketched clips).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from models.data import GROUPS, SketchSource, Trajectory
from models.dynamics import DynamicsModel
from models.frames import HEIGHT, WIDTH, to_tensor, to_uint8

if TYPE_CHECKING:
    from models.objects import ObjectMetrics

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
    observed: np.ndarray | None = None
    """uint8 (N, C, 72, 96, 3): the C context frames the model was given."""
    actions: np.ndarray | None = None
    """float32 (N, K, 2): the recorded actions the prediction followed."""
    offsets: list[int] = field(default_factory=list)
    """Frame index in its trajectory of each rollout's first context frame."""

    @property
    def sse_per_step(self) -> np.ndarray:
        """(K,) squared error summed over pixels (the training loss's unit)."""
        return self.mse_per_step * 3 * HEIGHT * WIDTH

    def head(self, n: int) -> Rollouts:
        """The first ``n`` rollouts (e.g. the few a strip or a video shows)."""
        return Rollouts(
            self.ground_truth[:n],
            self.predicted[:n],
            self.mse_per_step,
            self.trajectory_ids[:n],
            None if self.observed is None else self.observed[:n],
            None if self.actions is None else self.actions[:n],
            self.offsets[:n],
        )

    def save_npz(self, path: str | Path) -> Path:
        """``rollouts.npz`` for anyone's own metric: ``observed`` (N, C, 72, 96, 3) uint8,
        ``real`` and ``predicted`` (N, K, 72, 96, 3) uint8, ``actions`` (N, K, 2) float32,
        ``trajectory_ids`` and ``offsets`` (N,)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path,
            observed=self.observed,
            real=self.ground_truth[:, 1:],
            predicted=self.predicted[:, 1:],
            actions=self.actions.astype(np.float32),
            trajectory_ids=np.array(self.trajectory_ids),
            offsets=np.array(self.offsets, dtype=np.int64),
        )
        return path


def rollout_windows(
    trajectories: list[Trajectory], count: int, context: int, horizon: int, seed: int = 0
) -> list[tuple[Trajectory, int]]:
    """``count`` windows of ``context`` frames plus ``horizon`` steps, spread over the
    trajectories long enough for one: round-robin over them, each window at a random offset
    (seeded), so that rollouts start in every kind of situation, not only at the reset."""
    need = context - 1 + horizon
    usable = [t for t in trajectories if t.steps >= need]
    if not usable:
        raise ValueError(
            f"no trajectory has the {need} steps a {horizon}-step rollout after {context} "
            "context frames needs; shorten the horizon"
        )
    rng = np.random.default_rng([seed, 31337])
    return [
        (t, int(rng.integers(0, t.steps - need + 1)))
        for t in (usable[i % len(usable)] for i in range(count))
    ]


def open_loop_rollouts(
    model: DynamicsModel,
    trajectories: list[Trajectory],
    horizon: int,
    context: int = 1,
    device: torch.device | str = "cpu",
    offsets: list[int] | None = None,
    batch: int = 16,
) -> Rollouts:
    """Condition on ``context`` frames (and the actions between them) of each trajectory,
    from frame ``offsets[i]`` (default 0, the reset), then predict ``horizon`` frames from
    its recorded actions alone. ``batch`` rollouts are imagined at a time."""
    offsets = [0] * len(trajectories) if offsets is None else list(offsets)
    if len(offsets) != len(trajectories):
        raise ValueError(f"{len(offsets)} offsets for {len(trajectories)} trajectories")
    need = context - 1 + horizon
    pairs = [(t, o) for t, o in zip(trajectories, offsets, strict=True) if t.steps - o >= need]
    if not pairs:
        raise ValueError(
            f"no trajectory has the {need} steps a {horizon}-step rollout after "
            f"{context} context frames needs; shorten the horizon"
        )
    observed = np.stack([t.frames[o : o + context] for t, o in pairs])
    past = np.stack([t.actions[o : o + context - 1] for t, o in pairs])
    future = np.stack([t.actions[o + context - 1 : o + need] for t, o in pairs])
    real = np.stack([t.frames[o + context : o + context + horizon] for t, o in pairs])
    model = model.to(device)
    was = model.training
    model.eval()
    predicted = np.empty_like(real)
    with torch.no_grad():
        for i in range(0, len(pairs), batch):
            pred = model.imagine(
                to_tensor(observed[i : i + batch], device),
                torch.as_tensor(past[i : i + batch], device=device),
                torch.as_tensor(future[i : i + batch], device=device),
            )
            predicted[i : i + batch] = to_uint8(pred.float())
    model.train(was)
    err = (predicted.astype(np.float32) - real.astype(np.float32)) / 255.0
    last = observed[:, -1:]
    return Rollouts(
        ground_truth=np.concatenate([last, real], axis=1),
        predicted=np.concatenate([last, predicted], axis=1),
        mse_per_step=np.square(err).mean(axis=(0, 2, 3, 4)),
        trajectory_ids=[t.id for t, _ in pairs],
        observed=observed,
        actions=future.astype(np.float32),
        offsets=[o for _, o in pairs],
    )


def segment_rollouts(
    rollouts: Rollouts, trajectories: dict[str, Trajectory]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Ground-truth object masks of the rollouts' frames, from the arena itself: each
    trajectory is replayed from its variant and seed (``sim.segmentation``) and segmented at
    the last observed frame and at every true future frame.

    Returns (real classes (N, K, 72, 96), observed classes (N, 72, 96), real instances,
    observed instances, the object instances of all C context frames (N, C, 72, 96), -1
    where no object), or None when a trajectory does not store its variant and seed, or
    its replay does not give back its stored frames (another renderer or arena version).
    """
    from sim.variants import make

    c = rollouts.observed.shape[1]
    k = rollouts.ground_truth.shape[1] - 1
    real_cls = np.empty((len(rollouts.offsets), k, HEIGHT, WIDTH), np.uint8)
    real_ins = np.empty(real_cls.shape, np.int32)
    obs_cls = np.empty((len(rollouts.offsets), HEIGHT, WIDTH), np.uint8)
    obs_ins = np.empty(obs_cls.shape, np.int32)
    ctx_ins = np.empty((len(rollouts.offsets), c, HEIGHT, WIDTH), np.int32)
    envs: dict[str, Any] = {}
    try:
        for i, (tid, offset) in enumerate(
            zip(rollouts.trajectory_ids, rollouts.offsets, strict=True)
        ):
            traj = trajectories[tid]
            if traj.variant is None or traj.seed is None:
                return None
            env = envs.get(traj.variant) or envs.setdefault(traj.variant, make(traj.variant))
            frame, _ = env.reset(seed=int(traj.seed))
            last_observed = offset + c - 1
            for t in range(last_observed + k + 1):
                if t > 0:
                    frame, *_ = env.step(traj.actions[t - 1])
                if t < offset:
                    continue
                if not np.array_equal(frame, traj.frames[t]):
                    return None
                seg = env.unwrapped.render_segmentation()
                if t <= last_observed:
                    ctx_ins[i, t - offset] = seg.object_instances()
                if t < last_observed:
                    continue
                if t == last_observed:
                    obs_cls[i], obs_ins[i] = seg.classes, seg.instances
                else:
                    real_cls[i, t - last_observed - 1] = seg.classes
                    real_ins[i, t - last_observed - 1] = seg.instances
    finally:
        for env in envs.values():
            env.close()
    return real_cls, obs_cls, real_ins, obs_ins, ctx_ins


def object_report(
    rollouts: Rollouts,
    trajectories: list[Trajectory],
    horizons: Sequence[int] | None = None,
) -> ObjectMetrics:
    """The object metric (``models.objects``) of the rollouts beside the copy-last-frame
    baseline: ground truth from the arena's segmentation where the trajectories replay, else
    the colour detector on the real frames (the result says which)."""
    from models.objects import DEFAULT_HORIZONS, object_metrics

    by_id = {t.id: t for t in trajectories}
    masks = segment_rollouts(rollouts, by_id)
    kwargs: dict[str, Any] = {}
    if masks is not None:
        real_cls, obs_cls, real_ins, obs_ins, ctx_ins = masks
        kwargs = dict(
            real_masks=real_cls,
            observed_masks=obs_cls,
            real_instances=real_ins,
            observed_instances=obs_ins,
            context_instances=ctx_ins,
        )
    return object_metrics(
        rollouts.ground_truth[:, 0],
        rollouts.ground_truth[:, 1:],
        rollouts.predicted[:, 1:],
        horizons=DEFAULT_HORIZONS if horizons is None else horizons,
        **kwargs,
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
