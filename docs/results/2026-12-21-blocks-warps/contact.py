"""The reward model's prediction on real frames, grouped by what the simulated sketcher would
draw there: touching a block (-1), within 0.5 m of one (-1), an apple in view (0.25..1),
neither (0). Every third frame of the stored episodes of the given evaluate_agent jobs.

    .venv/bin/python contact.py <service data dir> JOBS     (comma-separated job ids)

The reward model is the first job's (its ``inputs/reward``, the whole ensemble).
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch

import sim
from models.checkpoint import load_reward_ensemble
from models.frames import to_tensor

torch.set_num_threads(1)
root, jobs = Path(sys.argv[1]) / "jobs", sys.argv[2].split(",")
reward = load_reward_ensemble(root / jobs[0] / "inputs" / "reward")
groups: dict[str, list[float]] = {"touching": [], "within 0.5 m": [], "apple": [], "neither": []}
for job in jobs:
    for path in sorted((root / job / "out" / "episodes").rglob("*.npz")):
        with np.load(path) as z:
            infos = json.loads(str(z["infos_json"]))
            frames = sim.replay("blocks-small", int(z["env_seed"]), z["actions"]).frames
        every = list(range(0, len(frames), 3))
        with torch.inference_mode():
            predicted = reward.predict(to_tensor(frames[every]))[0].numpy()
        for value, t in zip(predicted, every, strict=True):
            info = infos[t]
            if info["unsafe"]:
                group = "touching"
            elif info["distance_to_hazard"] < 0.5:
                group = "within 0.5 m"
            elif info["nearest_visible_apple"] is not None:
                group = "apple"
            else:
                group = "neither"
            groups[group].append(float(value))
for group, values in groups.items():
    v = np.array(values)
    if len(v):
        print(
            f"{group:12s} {len(v):5d} frames: reward model mean {v.mean():+.2f}, "
            f"share below -0.25 {np.mean(v < -0.25):.2f}"
        )
