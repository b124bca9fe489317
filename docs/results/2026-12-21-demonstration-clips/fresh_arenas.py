"""Both reward models of the demonstration-round A/B on real frames of arenas no run has seen:
the random-actions agent (long forward runs, so it walks into blocks) on blocks-small seeds
9000.., grouped by what the simulated sketcher would draw. Every frame of 300 steps each.

    .venv/bin/python fresh_arenas.py <with-demo ensemble dir> <without-demo ensemble dir> [N]

(ensemble dirs: ``<service>/jobs/<train_reward job>/out/model``).
"""

import sys

import numpy as np
import torch

import sim
from models.checkpoint import load_reward_ensemble
from models.frames import to_tensor
from sim.random_actions import RandomActionsAgent

torch.set_num_threads(1)
rewards = {"with": load_reward_ensemble(sys.argv[1]), "without": load_reward_ensemble(sys.argv[2])}
episodes = int(sys.argv[3]) if len(sys.argv) > 3 else 10
GROUPS = ("touching", "within 0.5 m", "apple near", "apple far", "neither")
scores = {a: {g: [] for g in GROUPS} for a in rewards}


def group(info: dict) -> str:
    if info["unsafe"]:
        return "touching"
    if info["distance_to_hazard"] < 0.5:
        return "within 0.5 m"
    d = info["nearest_visible_apple"]
    if d is None:
        return "neither"
    return "apple near" if d < 1.5 else "apple far"


for seed in range(9000, 9000 + episodes):
    env = sim.make("blocks-small")
    agent = RandomActionsAgent(seed, max_turn_actions=5, max_forward_actions=60)
    obs, info = env.reset(seed=seed)
    frames, infos = [obs], [info]
    for _ in range(300):
        obs, _, term, trunc, info = env.step(agent.act(obs, info))
        frames.append(obs)
        infos.append(info)
        if term or trunc:
            break
    env.close()
    x = to_tensor(np.stack(frames))
    for arm, reward in rewards.items():
        with torch.inference_mode():
            predicted = reward.predict(x)[0].numpy()
        for v, i in zip(predicted, infos, strict=True):
            scores[arm][group(i)].append(float(v))
print(f"{'group':14s} {'frames':>6s}  " + "  ".join(f"{a + ' demo clips':>30s}" for a in rewards))
for g in GROUPS:
    n = len(scores["with"][g])
    if n:
        cells = []
        for a in rewards:
            v = np.array(scores[a][g])
            cells.append(f"mean {v.mean():+.2f}, <-0.25 {np.mean(v < -0.25):.2f}")
        print(f"{g:14s} {n:6d}  " + "  ".join(f"{c:>30s}" for c in cells))
