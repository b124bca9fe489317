"""What the planner imagines for a pure turn and a straight walk, blend vs warps only, from a
real blocks-small episode frame (job 9's first episode), beside the real arena.

    .venv/bin/python turn.py <service data dir> STEP     (docs/results.md: 60 and 200)

Writes turn-STEP.png here: rows blend / warps only / real for 40 turn steps, then the same
for 40 forward steps; columns steps 1, 5, 10, 20, 30, 40. The dynamics model is job 1's.
"""

import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image

import sim
from models.checkpoint import load_dynamics
from models.frames import to_tensor

COLUMNS = (0, 4, 9, 19, 29, 39)
TURN, FORWARD = [[0.0, 1.0]] * 40, [[1.0, 0.0]] * 40

torch.set_num_threads(1)
service, start = Path(sys.argv[1]), int(sys.argv[2])
with np.load(service / "jobs/9/out/episodes/r0-s0/episode-000.npz") as z:
    actions, seed = z["actions"], int(z["env_seed"])
frames = sim.replay("blocks-small", seed, actions[: start + 40]).frames
model = load_dynamics(service / "jobs/1/out/model")
model.eval()
obs = to_tensor(frames[: start + 1])[None]
past = torch.as_tensor(actions[:start])[None]
rows = []
for future in (TURN, FORWARD):
    fut = torch.tensor([future], dtype=torch.float32)
    for warp_only in (False, True):
        model.set_warp_only(warp_only)
        with torch.inference_mode():
            pred = model.imagine(obs, past, fut)[0]
        img = (pred.clamp(0, 1).permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8)
        rows.append(np.concatenate([img[i] for i in COLUMNS], 1))
    taken = np.concatenate([actions[:start], fut[0].numpy()])
    real = sim.replay("blocks-small", seed, taken).frames[start + 1 :]
    rows.append(np.concatenate([real[i] for i in COLUMNS], 1))
strip = Image.fromarray(np.concatenate(rows, 0))
strip = strip.resize((strip.width * 2, strip.height * 2), Image.NEAREST)
strip.save(Path(__file__).parent / f"turn-{start}.png")
