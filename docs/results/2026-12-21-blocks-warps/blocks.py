"""The red blocks in imagined vs real frames on sustained turns and walks from the agent's own
states: block pixels (walks: how much nearer they look) and their centroid's x (turns).

    .venv/bin/python blocks.py <service data dir>     (docs/results.md's table)

Start states every 60 steps of the episodes of evaluate_agent jobs 9-16 where a block shows
(at least 20 pixels); the dynamics model is job 1's.
"""

import sys
from pathlib import Path

import numpy as np
import torch

import sim
from models.checkpoint import load_dynamics
from models.frames import to_tensor
from models.objects import detect

H = (5, 10, 20, 30)


def u8(x: torch.Tensor) -> np.ndarray:
    return (x.clamp(0, 1).permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)


def shown(mask: np.ndarray) -> float:
    """The block's centroid x, or NaN where fewer than 5 pixels show it."""
    return np.nonzero(mask)[1].mean() if mask.sum() >= 5 else np.nan


torch.set_num_threads(1)
service = Path(sys.argv[1])
model = load_dynamics(service / "jobs/1/out/model")
model.eval()
starts = []
for job in range(9, 17):
    for path in sorted((service / f"jobs/{job}/out/episodes").rglob("*.npz")):
        with np.load(path) as z:
            for t in range(40, 880, 60):
                starts.append((int(z["env_seed"]), z["actions"][:t]))
for name, a in (("forward", (1.0, 0.0)), ("turn", (0.0, 1.0))):
    fut = np.tile(np.array(a, np.float32), (max(H), 1))
    rows = {h: [] for h in H}
    for seed, past in starts:
        t = len(past)
        frames = sim.replay("blocks-small", seed, np.concatenate([past, fut])).frames
        m0 = detect(frames[t])["block"]
        if m0.sum() < 20:
            continue
        obs, act = to_tensor(frames[: t + 1])[None], torch.as_tensor(past)[None]
        preds = []
        for warp_only in (False, True):
            model.set_warp_only(warp_only)
            with torch.inference_mode():
                preds.append(u8(model.imagine(obs, act, torch.as_tensor(fut)[None])[0]))
        x0 = np.nonzero(m0)[1].mean()
        for h in H:
            masks = [detect(f)["block"] for f in (frames[t + h], preds[0][h - 1], preds[1][h - 1])]
            rows[h].append(
                [m.sum() / m0.sum() for m in masks] + [abs(shown(m) - x0) for m in masks]
            )
    print(f"{name}: {len(rows[H[0]])} start states with a block in view")
    for h in H:
        r = np.array(rows[h])
        if name == "forward":
            real, blend, warps = (np.median(r[:, i]) for i in range(3))
            print(
                f"  h={h}: block pixels / at the start (medians): real {real:.2f}, "
                f"blend {blend:.2f}, warps only {warps:.2f}"
            )
        else:
            shift = [np.nanmean(r[:, i]) for i in (3, 4, 5)]
            seen = [np.mean(~np.isnan(r[:, i])) for i in (3, 4, 5)]
            print(
                f"  h={h}: block centroid |x shift| px where visible (share visible): "
                f"real {shift[0]:.1f} ({seen[0]:.2f}), blend {shift[1]:.1f} ({seen[1]:.2f}), "
                f"warps only {shift[2]:.1f} ({seen[2]:.2f})"
            )
