"""Hazard coverage of each arm's query rounds and what its reward models learned from it.

    .venv/bin/python coverage.py <service data dir> <random-baseline job> ARM=WORKDIR ...

Per arm (a pipeline work folder): for every query round, its clips, the clips whose sketch
holds -1 (the simulated sketcher's hazard value), the -1 timesteps and the share of them
whose frame shows a block (over 2% of its pixels in the blocks' red); then both reward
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


def red_share(frames: np.ndarray) -> np.ndarray:
    """Share of each frame's pixels in the blocks' red (the proxy for "a block in view": no
    other object of blocks-small is that colour)."""
    f = frames.astype(int)
    return ((f[..., 0] > 110) & (f[..., 1] < 70) & (f[..., 2] < 70)).mean(axis=(-1, -2))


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
        rows = db.execute(
            "select s.[values], c.provenance, r.job_id from sketches s "
            "join clips c on c.id = s.clip_id join query_rounds r on r.id = c.round_id "
            "where c.round_id = ?",
            (step["round_id"],),
        ).fetchall()
        hazard, seen = [], []
        for values, provenance, job in rows:
            v = np.array(json.loads(values))
            query = json.loads(provenance)["query_id"]
            with np.load(service / "jobs" / str(job) / "out" / "queries" / f"{query}.npz") as z:
                shown = red_share(z["frames"]) > 0.02
            hazard.append(int((v <= -0.99).sum()))
            seen.append(int(((v <= -0.99) & shown).sum()))
        print(
            f"{name:22s} round {step['round_id']:3d}: {len(rows):3d} sketches, "
            f"{sum(h > 0 for h in hazard):3d} with -1, {sum(hazard):5d} -1 timesteps, "
            f"{sum(seen) / max(sum(hazard), 1):4.0%} of them with a block in view"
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
