"""Speed of the MPC agent (and of one query-synthesis step) for the ``tiny`` and ``small`` presets.

For each preset, with the paper's planner settings (128 sequences x 100 steps, replan every 50):

- one replan's rollouts three ways, side by side in one run, on the same 128 sequences from
  the same latent: *shared* (the default: one batch per step over the distinct action prefixes),
  *batched* (all 128 rollouts in one batch every step) and *loop* (one rollout at a time, batch
  1; timed on ``--loop-rollouts`` of the 128 and scaled to 128, each rollout costing the same);
  imagined frames/s = 128 x 100 rollout frames / time;
- one whole replan (encode the history + imagine + score), for a history of 1 and of 851 frames;
- a full 900-step episode of the MPC agent in the real arena (``blocks-medium`` by default:
  walls, so no fall ends it early);
- one optimiser step of ``max_reward`` synthesis (16 clips x 50 frames, forward + backward).

Wall-clock seconds and the process's CPU seconds are both reported: the machine is shared, and
the load average is printed next to the numbers. Weights are random (speed does not depend on
them).

    .venv/bin/python bench/mpc_speed.py                  # print the table
    .venv/bin/python bench/mpc_speed.py --write-docs     # and record it in docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from common import cpu_model  # bench/common.py

from models.allocator import ENV_VAR, current_allocator, reexec_with_allocator

DOCS = Path(__file__).resolve().parent.parent / "docs" / "benchmarks.md"
SECTION = "## Query synthesis and MPC"
BEGIN, END = "<!-- mpc_speed:begin -->", "<!-- mpc_speed:end -->"


def load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


class Timer:
    """Wall and CPU seconds of a block; on a GPU its queued kernels are waited for at both
    ends, so the wall time is the work's."""

    def __enter__(self) -> Timer:
        _sync()
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc) -> None:
        _sync()
        self.wall = time.perf_counter() - self.wall
        self.cpu = time.process_time() - self.cpu


def _sync() -> None:
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def build(preset_name: str, precision: str, device: str = "auto"):
    from models import presets
    from models.dynamics import DynamicsModel
    from models.mpc import MPCConfig, MPCPlanner
    from models.reward import RewardModel

    torch.manual_seed(0)
    preset = presets.get(preset_name)
    dynamics, reward = DynamicsModel(preset.dynamics), RewardModel(preset.reward)
    planner = MPCPlanner(dynamics, reward, MPCConfig(precision=precision, device=device))
    return dynamics, reward, planner


def bench_preset(name: str, args: argparse.Namespace) -> dict[str, float]:
    from models.mpc import sample_action_sequences
    from models.runtime import autocast

    dynamics, reward, planner = build(name, args.precision, args.device)
    cfg = planner.config
    n, horizon = cfg.num_samples, cfg.horizon
    out: dict[str, float] = {"precision": planner.precision, "device": planner.device.type}
    history = np.random.default_rng(0).integers(0, 256, (851, 72, 96, 3), dtype=np.uint8)
    actions = np.zeros((850, 2), np.float32)
    seqs, _, _ = sample_action_sequences(n, horizon, generator=torch.Generator().manual_seed(0))

    def imagine(sequences: torch.Tensor, share: bool) -> None:
        with torch.inference_mode(), autocast(planner.device, planner.precision):
            latent = planner.encode(history[:1], actions[:0])
            planner.imagine(latent, sequences, share_prefixes=share)

    # Warm up every path once with the timed call: oneDNN generates a kernel for each new
    # (layer, batch size) on first use, and the shared path's batch sizes change at nearly
    # every step, so its first call measures kernel generation (about 1.2 s at `tiny`),
    # which an episode pays once, in its first replan (the episode below includes it).
    imagine(seqs, True)
    imagine(seqs, False)
    imagine(seqs[:1], False)
    with Timer() as t:
        imagine(seqs, True)
    out["shared_s"], out["shared_cpu_s"] = t.wall, t.cpu
    with Timer() as t:
        imagine(seqs, False)
    out["batched_s"], out["batched_cpu_s"] = t.wall, t.cpu
    k = min(args.loop_rollouts, n)
    with Timer() as t:
        for i in range(k):  # the baseline being measured: one rollout at a time
            imagine(seqs[i : i + 1], False)
    out["loop_s"], out["loop_cpu_s"] = t.wall * n / k, t.cpu * n / k
    out["frames_per_s_shared"] = n * horizon / out["shared_s"]
    out["frames_per_s_batched"] = n * horizon / out["batched_s"]
    out["frames_per_s_loop"] = n * horizon / out["loop_s"]

    for frames in (1, 851):
        with Timer() as t:
            planner.plan(history[:frames], actions[: frames - 1], generator=torch.Generator())
        out[f"replan_{frames}_s"], out[f"replan_{frames}_cpu_s"] = t.wall, t.cpu

    out.update(bench_episode(planner, args))
    out.update(bench_synthesis(dynamics, reward, args, planner.device))
    return out


def bench_episode(planner, args: argparse.Namespace) -> dict[str, float]:
    import sim
    from models.evaluation import run_episode
    from models.mpc import MPCAgent

    if args.episode_steps <= 0:
        return {}
    agent = MPCAgent(planner, seed=0)
    env = sim.make(args.variant)
    try:
        with Timer() as t:
            ep = run_episode(env, agent, env_seed=0, max_steps=args.episode_steps)
    finally:
        env.close()
    return {
        "episode_steps": ep.length,
        "episode_replans": len(agent.plans),
        "episode_s": t.wall,
        "episode_cpu_s": t.cpu,
    }


def bench_synthesis(
    dynamics, reward, args: argparse.Namespace, device: torch.device
) -> dict[str, float]:
    from models.runtime import autocast, resolve_precision

    precision = resolve_precision(args.precision, device)
    obs = torch.rand(16, 10, 3, 72, 96, device=device)
    latent = dynamics.encode(obs, torch.zeros(16, 9, 2, device=device)).detach()
    u = torch.zeros(16, 50, 2, device=device, requires_grad=True)

    def step() -> None:
        with autocast(device, precision):
            feats, _ = dynamics.rollout(latent, torch.tanh(u))
            value = reward(dynamics.decode(feats, latent.frame).flatten(0, 1)).float().mean()
        torch.autograd.grad(value, u)

    step()
    with Timer() as t:
        step()
    return {"synthesis_step_s": t.wall, "synthesis_step_cpu_s": t.cpu}


def _on(r: dict) -> str:
    return "" if r.get("device", "cpu") == "cpu" else f", {r['device']}"


def table(results: dict[str, dict[str, float]], args: argparse.Namespace, loads: tuple) -> str:
    rows = [
        ("imagined frames/s, shared prefixes (default)", "frames_per_s_shared", "{:.0f}"),
        ("imagined frames/s, all 128 batched", "frames_per_s_batched", "{:.0f}"),
        ("imagined frames/s, one rollout at a time", "frames_per_s_loop", "{:.0f}"),
        ("rollouts of one replan: shared, s", "shared_s", "{:.1f}"),
        ("rollouts of one replan: batched, s", "batched_s", "{:.1f}"),
        ("rollouts of one replan: loop, s", "loop_s", "{:.1f}"),
        ("speed-up batched / loop, wall (CPU time)", None, "batched"),
        ("speed-up shared / loop, wall (CPU time)", None, "shared"),
        ("one replan, history 1 frame, s (CPU s)", "replan_1_s", "cpu"),
        ("one replan, history 851 frames, s (CPU s)", "replan_851_s", "cpu"),
        ("episode: steps / replans", "episode_steps", "episode"),
        ("episode, s (CPU s)", "episode_s", "cpu"),
        ("episode scaled to 900 steps, min", None, "per900"),
        ("synthesis: one Adam step, 16 clips x 50 frames, s", "synthesis_step_s", "cpu"),
    ]
    names = list(results)
    lines = [
        "| | "
        + " | ".join(f"`{n}` ({results[n]['precision']}{_on(results[n])})" for n in names)
        + " |",
        "|---|" + "---:|" * len(names),
    ]
    for label, key, fmt in rows:
        cells = []
        for n in names:
            r = results[n]
            if (
                key is not None
                and key not in r
                or fmt in ("episode", "per900")
                and ("episode_s" not in r)
            ):
                cells.append("n/a")
            elif fmt in ("batched", "shared"):
                wall = r["loop_s"] / r[f"{fmt}_s"]
                cpu = r["loop_cpu_s"] / r[f"{fmt}_cpu_s"]
                cells.append(f"{wall:.1f}x ({cpu:.1f}x)")
            elif fmt == "cpu":
                cells.append(f"{r[key]:.2f} ({r[key[:-2] + '_cpu_s']:.2f})")
            elif fmt == "episode":
                cells.append(f"{r.get('episode_steps', 0)} / {r.get('episode_replans', 0)}")
            elif fmt == "per900":
                steps = max(r.get("episode_steps", 0), 1)
                cells.append(f"{r.get('episode_s', 0) * 900 / steps / 60:.1f}")
            else:
                cells.append(fmt.format(r[key]))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    head = (
        f"Machine: {cpu_model()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{torch.get_num_threads()} intra-op thread(s), allocator {current_allocator()} "
        f"(models/allocator.py); load average (1, 5, 15 min) "
        f"{loads[0]} before, {loads[1]} after. Loop timed on {args.loop_rollouts} of the 128 "
        f"rollouts and scaled to 128. Episode in `{args.variant}`."
    )
    return head + "\n\n" + "\n".join(lines)


def write_docs(text: str, command: str) -> None:
    block = f"{BEGIN}\nCommand: `{command}`\n\n{text}\n{END}"
    doc = DOCS.read_text() if DOCS.exists() else "# Benchmarks\n"
    if BEGIN in doc and END in doc:
        before, rest = doc.split(BEGIN, 1)
        doc = before + block + rest.split(END, 1)[1]
    elif SECTION in doc:
        doc = doc.replace(SECTION, f"{SECTION}\n\n{block}", 1)
    else:
        doc = doc.rstrip("\n") + f"\n\n{SECTION}\n\n{block}\n"
    DOCS.write_text(doc)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", default="tiny,small", help="comma-separated presets")
    parser.add_argument("--precision", default="auto", help="auto, float32 or bfloat16")
    parser.add_argument("--threads", type=int, default=0, help="intra-op threads (0: default)")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    parser.add_argument("--loop-rollouts", type=int, default=8, help="rollouts the loop times")
    parser.add_argument("--episode-steps", type=int, default=900, help="0 skips the episode")
    parser.add_argument("--variant", default="blocks-medium", help="arena of the episode")
    parser.add_argument("--write-docs", action="store_true", help=f"record the table in {DOCS}")
    args = parser.parse_args()
    reexec_with_allocator()  # as training and evaluation jobs run (REQUEST3D_ALLOCATOR)
    if args.threads:
        torch.set_num_threads(args.threads)
    loads = [load()]
    results = {}
    for name in args.presets.split(","):
        results[name] = bench_preset(name, args)
        print(
            name,
            {k: round(v, 3) if isinstance(v, float) else v for k, v in results[name].items()},
            flush=True,
        )
    loads.append(load())
    text = table(results, args, tuple(loads))
    print(text)
    if args.write_docs:
        env = "".join(
            f"{name}={os.environ[name]} "
            for name in ("OMP_WAIT_POLICY", ENV_VAR)
            if name in os.environ
        )
        command = env + ".venv/bin/python " + " ".join(sys.argv)
        write_docs(text, command)


if __name__ == "__main__":
    main()
