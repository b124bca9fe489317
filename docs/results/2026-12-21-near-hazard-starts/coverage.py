"""Hazard coverage of each arm's query rounds and what its reward models learned from it.

    .venv/bin/python coverage.py <service data dir> <random-baseline job> ARM=WORKDIR ...

Per arm (a pipeline work folder): for every query round, its clips, the clips whose sketch
holds -1 (the simulated sketcher's hazard value) and the -1 timesteps; then both reward
models (first and second round) on the real frames of the random-actions baseline's stored
episodes (every third frame, replayed in the arena), grouped as the sketcher would draw
them: touching a block, within 0.5 m of one, an apple within 1.5 m in view, another apple
in view, neither. A model that the planner can use scores touching well below 0 (the MPC
agent's ``replan_below`` is -0.25).
"""

import json
import sqlite3
import sys
from pathlib import Path

import numpy as np
import torch

import sim
from models.checkpoint import load_reward_ensemble
from models.frames import to_tensor

torch.set_num_threads(1)
service = Path(sys.argv[1])
random_job = int(sys.argv[2])
arms = dict(a.split("=", 1) for a in sys.argv[3:])
db = sqlite3.connect(service / "request3d.db")
ROUNDS = ("round1_random", "round1_demonstration", "round2_max", "round2_min")
GROUPS = ("touching", "within 0.5 m", "apple near", "apple far", "neither")


def group(info: dict) -> str:
    if info["unsafe"]:
        return "touching"
    if info["distance_to_hazard"] < 0.5:
        return "within 0.5 m"
    d = info["nearest_visible_apple"]
    if d is None:
        return "neither"
    return "apple near" if d < 1.5 else "apple far"


frames, groups = [], []
for path in sorted((service / "jobs" / str(random_job) / "out" / "episodes").rglob("*.npz")):
    with np.load(path) as z:
        infos = json.loads(str(z["infos_json"]))
        real = sim.replay("blocks-small", int(z["env_seed"]), z["actions"]).frames
    every = list(range(0, len(real), 3))
    frames.append(real[every])
    groups += [group(infos[t]) for t in every]
frames_all = np.concatenate(frames)
groups_np = np.array(groups)
print(f"real frames: {len(groups)} ({', '.join(f'{g} {(groups_np == g).sum()}' for g in GROUPS)})")

for arm, work in arms.items():
    state = json.loads((Path(work) / "pipeline-state.json").read_text())
    steps = state["steps"]
    print(f"\n## {arm} ({work})")
    for name in ROUNDS:
        step = steps.get(f"main.{name}")
        if step is None:
            continue
        values = [
            np.array(json.loads(v))
            for (v,) in db.execute(
                "select s.[values] from sketches s join clips c on c.id = s.clip_id "
                "where c.round_id = ?",
                (step["round_id"],),
            )
        ]
        hazard = [int((v <= -0.99).sum()) for v in values]
        print(
            f"{name:22s} round {step['round_id']:3d}: {len(values):3d} sketches, "
            f"{sum(h > 0 for h in hazard):3d} with -1, {sum(hazard):5d} -1 timesteps"
        )
    for name in ("train_reward1", "train_reward2"):
        step = steps.get(f"main.{name}")
        if step is None:
            continue
        folder = service / "jobs" / str(step["job_id"]) / "out" / "model"
        reward = load_reward_ensemble(folder)
        with torch.inference_mode():
            predicted = np.concatenate(
                [
                    reward.predict(to_tensor(frames_all[i : i + 256]))[0].numpy()
                    for i in range(0, len(frames_all), 256)
                ]
            )
        cells = []
        for g in GROUPS:
            v = predicted[groups_np == g]
            if len(v):
                cells.append(f"{g} {v.mean():+.2f} (<-0.25: {np.mean(v < -0.25):.0%})")
        print(f"{name}: " + "; ".join(cells))
