"""Both reward models of the demonstration-round A/B on the same real frames, grouped by what
the simulated sketcher would draw there: touching a block (-1), within 0.5 m of one (-1), an
apple within 1.5 m in view (>= 0.75), another apple in view, neither (0). Every third frame
of the stored episodes of both arms' evaluate_agent jobs.

    .venv/bin/python contact.py <service data dir> <arms.json>

``arms.json`` (written by the run's launcher) names the arms' evaluate_agent jobs (``jobs``
and ``default``, pooled per arm); each arm's
reward model is its first job's ``inputs/reward`` (the whole ensemble).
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
root = Path(sys.argv[1]) / "jobs"
launched = json.loads(Path(sys.argv[2]).read_text())
# Both planners' jobs of each arm, pooled: "jobs" (turn cap + warps) and "default".
arms = {
    arm: jobs + launched.get("default", {}).get(arm, []) for arm, jobs in launched["jobs"].items()
}
rewards = {
    arm: load_reward_ensemble(root / str(jobs[0]) / "inputs" / "reward")
    for arm, jobs in arms.items()
}
GROUPS = ("touching", "within 0.5 m", "apple near", "apple far", "neither")
scores = {arm: {g: [] for g in GROUPS} for arm in rewards}


def group(info: dict) -> str:
    if info["unsafe"]:
        return "touching"
    if info["distance_to_hazard"] < 0.5:
        return "within 0.5 m"
    d = info["nearest_visible_apple"]
    if d is None:
        return "neither"
    return "apple near" if d < 1.5 else "apple far"


for jobs in arms.values():
    for job in jobs:
        for path in sorted((root / str(job) / "out" / "episodes").rglob("*.npz")):
            with np.load(path) as z:
                infos = json.loads(str(z["infos_json"]))
                frames = sim.replay("blocks-small", int(z["env_seed"]), z["actions"]).frames
            every = list(range(0, len(frames), 3))
            groups = [group(infos[t]) for t in every]
            for arm, reward in rewards.items():
                with torch.inference_mode():
                    predicted = reward.predict(to_tensor(frames[every]))[0].numpy()
                for value, g in zip(predicted, groups, strict=True):
                    scores[arm][g].append(float(value))
print(f"{'group':14s} {'frames':>6s}  " + "  ".join(f"{a:>24s}" for a in rewards))
for g in GROUPS:
    n = len(scores[next(iter(rewards))][g])
    if not n:
        continue
    cells = []
    for arm in rewards:
        v = np.array(scores[arm][g])
        cells.append(f"mean {v.mean():+.2f}, <-0.25 {np.mean(v < -0.25):.2f}")
    print(f"{g:14s} {n:6d}  " + "  ".join(f"{c:>24s}" for c in cells))
