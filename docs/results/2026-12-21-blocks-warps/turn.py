"""What the planner imagines for a pure turn and a straight walk, blend vs warps only, from a
real blocks-small episode frame (job 9's first episode, step 60)."""
import json, sys
import numpy as np, torch
from PIL import Image
import sim
from models.checkpoint import load_dynamics
from models.frames import to_tensor

torch.set_num_threads(1)
job = "/work/runs/blocks/service/jobs/9/out/episodes/r0-s0/episode-000.npz"
z = np.load(job)
actions, seed = z["actions"], int(z["env_seed"])
start = int(sys.argv[1]) if len(sys.argv) > 1 else 60
frames = sim.replay("blocks-small", seed, actions[: start + 40]).frames
model = load_dynamics("/work/runs/blocks/service/jobs/1/out/model")
model.eval()
obs = to_tensor(frames[: start + 1])[None]
act = torch.as_tensor(actions[:start])[None]
rows = []
for name, fut in (("turn", [[0.0, 1.0]] * 40), ("forward", [[1.0, 0.0]] * 40)):
    fut = torch.tensor([fut], dtype=torch.float32)
    for warp_only in (False, True):
        model.set_warp_only(warp_only)
        with torch.inference_mode():
            pred = model.imagine(obs, act, fut)[0]
        img = (pred.clamp(0, 1).permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8)
        rows.append(np.concatenate([img[i] for i in (0, 4, 9, 19, 29, 39)], 1))
    # the real arena for the same actions
    real = sim.replay("blocks-small", seed, np.concatenate([actions[:start], fut[0].numpy()])).frames[start + 1 :]
    rows.append(np.concatenate([real[i] for i in (0, 4, 9, 19, 29, 39)], 1))
Image.fromarray(np.concatenate(rows, 0)).resize((6 * 96 * 2, len(rows) * 72 * 2), Image.NEAREST).save(f"/work/runs/turn/turn-{start}.png")
print("ok")
