"""The red blocks in imagined vs real frames on sustained turns and walks from the agent's own
states: block pixels (walks: how much nearer they look) and their centroid's x (turns)."""
import sys
from pathlib import Path
import numpy as np, torch
import sim
from models.checkpoint import load_dynamics
from models.frames import to_tensor
from models.objects import detect

torch.set_num_threads(1)
model = load_dynamics("/work/runs/blocks/service/jobs/1/out/model"); model.eval()
H = (5, 10, 20, 30)
starts = []
for job in (9, 10, 11, 12, 13, 14, 15, 16):
    for path in sorted(Path(f"/work/runs/blocks/service/jobs/{job}/out/episodes").rglob("*.npz")):
        z = np.load(path)
        for t in range(40, 880, 60):
            starts.append((int(z["env_seed"]), z["actions"][:t]))
def u8(x): return (x.clamp(0, 1).permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)
for name, a in (("forward", (1.0, 0.0)), ("turn", (0.0, 1.0))):
    fut = np.tile(np.array(a, np.float32), (max(H), 1))
    rows = {h: [] for h in H}
    for seed, past in starts:
        t = len(past)
        frames = sim.replay("blocks-small", seed, np.concatenate([past, fut])).frames
        m0 = detect(frames[t])["block"]
        if m0.sum() < 20:
            continue
        obs = to_tensor(frames[: t + 1])[None]; act = torch.as_tensor(past)[None]
        preds = []
        for w in (False, True):
            model.set_warp_only(w)
            with torch.inference_mode():
                preds.append(u8(model.imagine(obs, act, torch.as_tensor(fut)[None])[0]))
        for h in H:
            masks = [detect(frames[t + h])["block"], detect(preds[0][h - 1])["block"], detect(preds[1][h - 1])["block"]]
            xs = [np.nonzero(m)[1].mean() if m.sum() >= 5 else np.nan for m in masks]
            x0 = np.nonzero(m0)[1].mean()
            rows[h].append([m.sum() / m0.sum() for m in masks] + [abs(x - x0) for x in xs])
    n = len(rows[H[0]])
    print(f"{name}: {n} start states with a block in view", flush=True)
    for h in H:
        r = np.array(rows[h])
        if name == "forward":
            print(f"  h={h}: block pixels / at the start: real {np.median(r[:, 0]):.2f}, blend {np.median(r[:, 1]):.2f}, warps only {np.median(r[:, 2]):.2f} (medians)")
        else:
            print(f"  h={h}: block centroid |x shift| px (where visible): real {np.nanmean(r[:, 3]):.1f} (visible {np.mean(~np.isnan(r[:, 3])):.2f}), blend {np.nanmean(r[:, 4]):.1f} ({np.mean(~np.isnan(r[:, 4])):.2f}), warps only {np.nanmean(r[:, 5]):.1f} ({np.mean(~np.isnan(r[:, 5])):.2f})")
