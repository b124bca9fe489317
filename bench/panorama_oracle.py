"""How far a memory of the context could take the learned simulator, before building one: an
*oracle* predictor that knows the true heading at every step re-projects the context frames
into each future view (rotation only: the agent's walking, parallax, is ignored) and is scored
with the object metric (``models.objects``) beside copying the last frame.

- ``reproject last``: only the last observed frame, turned by the true heading change (what a
  perfect warp of the skip path could do); where it does not cover the view, the copy's pixel.
- ``panorama``: every ``--stride``-th context frame and the last ten, the most recent that
  covers each pixel (a perfect panorama of the context); else the copy's pixel.

Both use ground truth the model never has (the heading), so they bound what a panorama memory
registered by learned odometry could reach; they are not models.

    .venv/bin/python bench/panorama_oracle.py --heldout DIR [--context 300] [--count 60]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from models.data import TrajectorySource
from models.diagnostics import Rollouts, rollout_windows, segment_rollouts
from models.objects import object_metrics
from sim import walker

H, W = walker.IMAGE_HEIGHT, walker.IMAGE_WIDTH
FOCAL = (H / 2) / math.tan(math.radians(walker.FOVY_DEG) / 2)
PITCH = math.radians(walker.CAMERA_PITCH_DEG)


def _camera_to_body() -> np.ndarray:
    """Columns: the camera's x (image right), y (image up), z (backwards) in the body frame."""
    x = np.array([0.0, -1.0, 0.0])
    y = np.array([-math.sin(PITCH), 0.0, math.cos(PITCH)])
    return np.stack([x, y, np.cross(x, y)], axis=1)


R_CB = _camera_to_body()
_v, _u = np.mgrid[0:H, 0:W]
RAYS = np.stack([(_u + 0.5 - W / 2) / FOCAL, -(_v + 0.5 - H / 2) / FOCAL, -np.ones((H, W))], -1)
RAYS = RAYS.reshape(-1, 3) @ R_CB.T  # (H*W, 3) in the body frame


def _yaw(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def reproject(frames: np.ndarray, yaws: np.ndarray, target_yaw: float, fallback: np.ndarray):
    """The view at ``target_yaw`` from ``frames`` (K, H, W, 3), latest first wins, turned by
    their yaws; pixels no frame covers come from ``fallback`` (H, W, 3)."""
    out = fallback.reshape(-1, 3).copy()
    todo = np.ones(H * W, dtype=bool)
    for frame, yaw in zip(frames[::-1], yaws[::-1], strict=True):  # the latest first
        d = RAYS @ (_yaw(yaw).T @ _yaw(target_yaw)).T  # target rays in frame's body frame
        cam = d @ R_CB  # ... in its camera frame
        front = cam[:, 2] < -1e-6
        u = W / 2 + FOCAL * cam[:, 0] / -np.where(front, cam[:, 2], -1)
        v = H / 2 - FOCAL * cam[:, 1] / -np.where(front, cam[:, 2], -1)
        ok = todo & front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        out[ok] = frame[v[ok].astype(int), u[ok].astype(int)]
        todo &= ~ok
        if not todo.any():
            break
    return out.reshape(H, W, 3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--heldout", type=Path, required=True)
    parser.add_argument("--context", type=int, default=300)
    parser.add_argument("--count", type=int, default=60)
    parser.add_argument("--horizon", type=int, default=50)
    parser.add_argument("--stride", type=int, default=5)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    trajs = list(TrajectorySource.from_dir(args.heldout))
    windows = rollout_windows(trajs, args.count, args.context, args.horizon)
    c, k = args.context, args.horizon
    truth = np.stack([t.frames[o + c - 1 : o + c + k] for t, o in windows])
    observed = np.stack([t.frames[o : o + c] for t, o in windows])
    preds = {"reproject last": [], "panorama": []}
    for t, o in windows:
        yaws = np.array([i["agent_yaw"] for i in t.infos], dtype=np.float64)
        last = o + c - 1
        keep = sorted(set(range(o, last + 1, args.stride)) | set(range(max(o, last - 9), last + 1)))
        for name, idx in (("reproject last", [last]), ("panorama", keep)):
            frames = [t.frames[last]]
            for step in range(1, k + 1):
                frames.append(
                    reproject(t.frames[idx], yaws[idx], yaws[last + step], t.frames[last])
                )
            preds[name].append(np.stack(frames))
    by_id = {t.id: t for t in trajs}
    base = Rollouts(
        truth,
        truth,
        np.zeros(k),
        [t.id for t, _ in windows],
        observed,
        np.stack([t.actions[o + c - 1 : o + c - 1 + k] for t, o in windows]),
        [o for _, o in windows],
    )
    masks = segment_rollouts(base, by_id)
    if masks is None:
        raise SystemExit("the held-out trajectories do not replay (no variant/seed)")
    real_cls, obs_cls, real_ins, obs_ins, ctx_ins = masks
    results = {}
    for name, pred in preds.items():
        m = object_metrics(
            truth[:, 0],
            truth[:, 1:],
            np.stack(pred)[:, 1:],
            real_masks=real_cls,
            observed_masks=obs_cls,
            real_instances=real_ins,
            observed_instances=obs_ins,
            context_instances=ctx_ins,
        )
        results[name] = m.to_dict()
        print(f"\n### {name} ({c} context frames)\n")
        print(m.to_table())
    if args.out:
        args.out.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
