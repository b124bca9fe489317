"""Training-step speed of the learned models: frames/s, model FLOP utilisation, peak memory.

For the ``tiny`` and ``small`` presets, one optimiser step of the dynamics model (latent
overshooting loss, Adam) and of the reward model (MSE, AdamW), in float32 and in bfloat16
autocast (bfloat16 only on a CPU that has it natively: AVX-512 BF16 or AMX), each in a fresh
subprocess (so peak RSS belongs to that configuration). Utilisation is achieved FLOP/s over
the float32 and the bfloat16 peak of a 2048x2048 matmul measured with the same threads in the
same process, just before and after the timed steps (the higher). ``--batch`` and
``--sequence-length`` shrink a step to fit a CPU (``--presets paper --kinds dynamics --batch 1
--sequence-length 300``: the paper's layer sizes, a shorter window than its 900 steps).

FLOPs per step: convolutions and matmuls counted by ``torch.utils.flop_counter`` (forward and
backward), plus the LSTMs analytically (PyTorch's CPU LSTM kernel is invisible to the
counter): 8 H (I + H) per LSTM step forward, twice that backward.

Usage (repository root)::

    .venv/bin/python bench/train_speed.py --threads 2 --steps 5 [--write-docs]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

from common import cpu_model  # bench/common.py

from models.allocator import CHOICES, ENV_VAR, allocator_env, current_allocator

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs" / "benchmarks.md"
BEGIN, END = "<!-- train_speed:begin -->", "<!-- train_speed:end -->"


def matmul_peak(threads: int, dtype_name: str, reps: int = 5, device: str = "cpu") -> float:
    """Best GFLOP/s of a square matmul: 2048 on a CPU, 8192 on a GPU (float32 there without
    TF32, PyTorch's default)."""
    import torch

    torch.set_num_threads(threads)
    dtype = {"f32": torch.float32, "bf16": torch.bfloat16}[dtype_name]
    n = 8192 if device == "cuda" else 2048
    a = torch.rand(n, n, device=device).to(dtype)
    b = torch.rand(n, n, device=device).to(dtype)
    a @ b
    _sync(device)
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def _sync(device: str) -> None:
    """Wait for the GPU's queued work (timings of CUDA kernels); nothing on a CPU."""
    if device == "cuda":
        import torch

        torch.cuda.synchronize()


def native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 natively (AVX-512 BF16 or AMX)."""
    from models.runtime import cpu_supports_bf16

    return cpu_supports_bf16()


def matmul_peaks(threads: int, reps: int = 5, device: str = "cpu") -> dict[str, float | None]:
    """float32 and bfloat16 matmul peaks; bfloat16 only where the CPU has it natively (any
    CUDA GPU the models run on has it).

    Without native bf16 PyTorch falls back to a reference kernel (about 0.2 GFLOP/s for this
    matmul on an AVX2-only AMD EPYC, 200x below float32): no meaningful peak, and a minute and
    a half per matmul. Training picks float32 there (``amp="auto"``).
    """
    bf16 = device == "cuda" or native_bf16()
    return {
        "f32": matmul_peak(threads, "f32", reps, device),
        "bf16": matmul_peak(threads, "bf16", reps, device) if bf16 else None,
    }


def _lstm_flops(hidden: int, inputs: int, steps: int) -> float:
    return 3 * 8 * hidden * (inputs + hidden) * steps  # forward + 2x backward


def uncounted_lstm_flops(model, loss, starts) -> float:
    """FLOPs of the dynamics model's LSTMs that ``FlopCounterMode`` does not see in one
    training step with these start points (``starts`` (B, N)).

    PyTorch's fused LSTM kernels (the next-state LSTM everywhere, the encoder's on CUDA) are
    invisible to the counter; the encoder LSTM unrolled into matmuls (the CPU default,
    ``encode_at``) it counts itself, so it is not added again.
    """
    m = model.config
    b = starts.shape[0]
    device = next(model.parameters()).device.type
    unrolled = model.encoder_unrolled if model.encoder_unrolled is not None else device == "cpu"
    enc_in = model.encoder_resnet.out_features + m.action_size
    encoder = 0.0 if unrolled else _lstm_flops(m.latent_size, enc_in, b * int(starts.max()))
    steps = b * loss.num_prediction_sequences * loss.predictions_length
    return encoder + _lstm_flops(m.latent_size, m.action_size, steps)


EARLIER_PRESETS = {
    "small-v0": (
        "small",
        {
            "model.frame_skip": "none",
            "sequence_length": 48,
            "loss.num_prediction_steps_sampled": 4,
        },
    ),
}
"""Earlier designs of a preset, to time beside today's: ``small-v0`` is ``small`` before the
frame skip path (no warp, 48-step windows, 4 decoded frames per start point)."""


def preset_named(name: str):  # noqa: ANN201
    """A preset of ``models.presets`` or of :data:`EARLIER_PRESETS`."""
    from models import presets
    from models.configs import replace

    if name in EARLIER_PRESETS:
        base, changes = EARLIER_PRESETS[name]
        p = presets.get(base)
        return replace(p, dynamics_train=replace(p.dynamics_train, **changes))
    return presets.get(name)


def worker(
    kind: str,
    preset: str,
    precision: str,
    threads: int,
    steps: int,
    batch: int | None = None,
    sequence_length: int | None = None,
    device: str = "cpu",
) -> dict:
    """Time ``steps`` training steps (after 2 warm-up steps) of one configuration.

    On ``device="cuda"`` the model, data and autocast are the GPU's, each step ends in a
    synchronize, and peak memory is the GPU's (``torch.cuda.max_memory_allocated``).

    ``batch`` overrides the preset's batch size (trajectories for the dynamics model, frames
    for the reward model) and ``sequence_length`` the dynamics model's training window: a
    ``paper`` step (48 windows of 900 steps) does not fit a CPU benchmark's time.
    """
    import numpy as np
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from models.dynamics import DynamicsModel, overshooting_loss, sample_overshooting
    from models.reward import RewardModel

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    amp = precision == "bf16"
    p = preset_named(preset)
    if kind == "dynamics":
        cfg = p.dynamics_train
        model = DynamicsModel(cfg.model).use_channels_last(cfg.channels_last).to(device)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        b, t = batch or cfg.batch_size, sequence_length or cfg.sequence_length
        frames = torch.rand(b, t + 1, 3, 72, 96, device=device)
        actions = torch.rand(b, t, 2, device=device) * 2 - 1
        gen = torch.Generator().manual_seed(0)
        draws = [sample_overshooting(b, t, cfg.loss, gen, device) for _ in range(steps + 3)]

        def loss_of(i):
            s, o = draws[i]
            return overshooting_loss(
                model, frames, actions, s, o, cfg.loss.predictions_length, cfg.loss.rarity_weight
            )

        def extra_flops(i):
            return uncounted_lstm_flops(model, cfg.loss, draws[i][0])

        def frames_of(i):
            s, o = draws[i]
            return b * (t + 1), b * int(s.max()) + o.numel()

    else:
        cfg = p.reward_train
        model = RewardModel(cfg.model).use_channels_last(cfg.channels_last).to(device)
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=cfg.betas)
        b = batch or cfg.batch_size
        x = torch.rand(b, 3, 72, 96, device=device)
        y = torch.rand(b, device=device) * 2 - 1

        def loss_of(i):
            return torch.nn.functional.mse_loss(model(x).float(), y)

        def extra_flops(i):
            return 0.0

        def frames_of(i):
            return b, b

    def step(i):
        with torch.autocast(device, dtype=torch.bfloat16, enabled=amp):
            loss = loss_of(i)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _sync(device)

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Peaks measured in this process right around its timed steps: on a shared machine the
    # load changes within minutes, so a denominator from another moment would mislead.
    peaks = [matmul_peaks(threads, reps=3, device=device)]
    step(0)
    step(1)
    counter = FlopCounterMode(display=False)
    with counter:
        with torch.autocast(device, dtype=torch.bfloat16, enabled=amp):
            loss = loss_of(2)
        loss.backward()
    opt.zero_grad(set_to_none=True)
    times, flops, window, model_frames = [], [], [], []
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    for i in range(3, steps + 3):
        t0 = time.perf_counter()
        step(i)
        times.append(time.perf_counter() - t0)
        w, mf = frames_of(i)
        window.append(w)
        model_frames.append(mf)
        flops.append(counter.get_total_flops() + extra_flops(i))  # counted once; draws vary
    peaks.append(matmul_peaks(threads, reps=3, device=device))
    med = statistics.median(times)
    return {
        "allocator": current_allocator(),
        "peak_f32": _best(p["f32"] for p in peaks),
        "peak_bf16": _best(p["bf16"] for p in peaks),
        "kind": kind,
        "preset": preset,
        "precision": precision,
        "threads": threads,
        "batch": b,
        "window": t if kind == "dynamics" else None,
        "step_s": med,
        "step_s_min": min(times),
        "gflop_per_step": float(np.mean(flops)) / 1e9,
        "gflop_s": float(np.mean(flops)) / 1e9 / med,
        "frames_per_s": float(np.mean(window)) / med,
        "model_frames_per_s": float(np.mean(model_frames)) / med,
        "device": device,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "peak_gpu_mb": torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else None,
        "rss_before_mb": rss0 / 1024,
    }


def _best(values) -> float | None:
    values = [v for v in values if v is not None]
    return max(values) if values else None


def _percent(x: float, peak: float | None) -> str:
    return "n/a" if peak is None else f"{100 * x / peak:.0f}%"


def _gflops(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.0f}"


def _batch(r: dict) -> str:
    return f"{r['batch']} x {r['window']}" if r.get("window") else str(r["batch"])


def _memory(r: dict) -> str:
    gpu = r.get("peak_gpu_mb")
    return f"{r['peak_rss_mb']:.0f}" + ("" if gpu is None else f" (GPU {gpu:.0f})")


def table(results: list[dict], best: dict[str, float]) -> str:
    rows = [
        "| model | preset | precision | allocator | batch (x window) | step (s, median) | frames/s "
        "| model frames/s | GFLOP/step | GFLOP/s | row's matmul peak f32 / bf16 "
        "| % of row's bf16 peak | % of best bf16 peak | % of best f32 peak | peak RSS (MB) |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        rows.append(
            f"| {r['kind']} | {r['preset']} | {r['precision']} "
            f"| {r.get('allocator', 'system')} | {_batch(r)} "
            f"| {r['step_s']:.3f} | {r['frames_per_s']:.0f} | {r['model_frames_per_s']:.0f} "
            f"| {r['gflop_per_step']:.1f} "
            f"| {r['gflop_s']:.1f} | {r['peak_f32']:.0f} / {_gflops(r['peak_bf16'])} "
            f"| {_percent(r['gflop_s'], r['peak_bf16'])} "
            f"| {_percent(r['gflop_s'], best['bf16'])} "
            f"| {_percent(r['gflop_s'], best['f32'])} | {_memory(r)} |"
        )
    return "\n".join(rows)


def _gpu_note(run: dict) -> str:
    if run.get("device") != "cuda":
        return ""
    import torch

    return f", timed on {torch.cuda.get_device_name(0)} (peak memory: RSS (GPU))"


def write_docs(block: str) -> None:
    text = DOCS.read_text() if DOCS.exists() else "# Benchmarks\n"
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        text = head + BEGIN + "\n" + block + "\n" + END + tail
    else:
        text = (
            text.rstrip()
            + "\n\n## Models (training)\n\n"
            + BEGIN
            + "\n"
            + block
            + "\n"
            + END
            + "\n"
        )
    DOCS.write_text(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "small"])
    parser.add_argument("--kinds", nargs="+", default=["dynamics", "reward"])
    parser.add_argument(
        "--precisions", nargs="+", help="Default: f32, and bf16 where the CPU has it natively."
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument(
        "--batch", type=int, help="Override every row's batch size (e.g. for --presets paper)."
    )
    parser.add_argument(
        "--sequence-length", type=int, help="Override the dynamics rows' training window."
    )
    parser.add_argument(
        "--allocators",
        nargs="+",
        default=["auto"],
        choices=CHOICES,
        help="Run every row under each memory allocator (models/allocator.py), e.g. "
        "--allocators system auto for a side-by-side comparison. Default: auto.",
    )
    parser.add_argument(
        "--device",
        default="cpu",
        choices=("cpu", "cuda"),
        help="cuda: time the steps on the GPU against its own matmul peaks (bf16 always).",
    )
    parser.add_argument("--write-docs", action="store_true")
    parser.add_argument("--save", help="Also write the raw results to this JSON file.")
    parser.add_argument("--render", help="Only render a --save file (no measuring).")
    parser.add_argument("--worker", nargs=3, metavar=("KIND", "PRESET", "PRECISION"))
    args = parser.parse_args()
    if args.worker:
        r = worker(
            *args.worker, args.threads, args.steps, args.batch, args.sequence_length, args.device
        )
        print(json.dumps(r))
        return

    if args.precisions is None:
        bf16 = args.device == "cuda" or native_bf16()
        args.precisions = ["f32", "bf16"] if bf16 else ["f32"]
    if args.render:
        run = json.loads(Path(args.render).read_text())
    else:
        run = {"load": os.getloadavg()[0], "threads": args.threads, "steps": args.steps}
        run["native_bf16"] = native_bf16()
        run["device"] = args.device
        run["before"] = matmul_peaks(args.threads, device=args.device)
        run["results"] = []
        for kind in args.kinds:
            for preset in args.presets:
                for precision in args.precisions:
                    for allocator in args.allocators:
                        cmd = [sys.executable, __file__, "--worker", kind, preset, precision]
                        cmd += ["--threads", str(args.threads), "--steps", str(args.steps)]
                        cmd += ["--device", args.device]
                        if args.batch:
                            cmd += ["--batch", str(args.batch)]
                        if args.sequence_length:
                            cmd += ["--sequence-length", str(args.sequence_length)]
                        env = allocator_env({**os.environ, ENV_VAR: allocator})
                        out = subprocess.run(
                            cmd, capture_output=True, text=True, cwd=ROOT, check=True, env=env
                        )
                        r = json.loads(out.stdout.strip().splitlines()[-1])
                        run["results"].append(r)
                        print(json.dumps(r), flush=True)
        run["after"] = matmul_peaks(args.threads, device=args.device)
        run["command"] = " ".join(a for a in sys.argv[1:] if a not in ("--write-docs",))
        if args.save:
            Path(args.save).write_text(json.dumps(run, indent=1))
    results = run["results"]
    best = {
        k: _best([run["before"][k], run["after"][k]] + [r[f"peak_{k}"] for r in results])
        for k in ("f32", "bf16")
    }
    bf16_note = (
        f"bfloat16 {_gflops(best['bf16'])} GFLOP/s; parent before / after all rows: float32 "
        f"{run['before']['f32']:.0f} / {run['after']['f32']:.0f}, bfloat16 "
        f"{_gflops(run['before']['bf16'])} / {_gflops(run['after']['bf16'])}"
        if best["bf16"] is not None
        else "no native bfloat16 on this CPU, so no bf16 peak or rows; parent before / after "
        f"all rows: float32 {run['before']['f32']:.0f} / {run['after']['f32']:.0f}"
    )
    import torch

    block = "\n".join(
        [
            table(results, best),
            "",
            f"Machine: {cpu_model()}, {os.cpu_count()} cores, {run['threads']} thread(s)"
            f"{_gpu_note(run)}; "
            f"1-min load average at start {run['load']:.2f} (the machine is shared). "
            f"PyTorch {torch.__version__}, Python {platform.python_version()}.",
            f"Matmul peak ({'8192x8192' if run.get('device') == 'cuda' else '2048x2048'}): a row's "
            "own peak is the best of 3 matmuls in that row's "
            "process just before and after its timed steps; the *best* peak is the highest "
            f"measured anywhere in the run (float32 {best['f32']:.0f} GFLOP/s, {bf16_note}), "
            "the conservative denominator.",
            f"Command: `.venv/bin/python bench/train_speed.py {run['command']} --write-docs`; "
            f"{run['steps']} timed steps after 2 warm-up steps, median reported.",
        ]
    )
    print(block)
    if args.write_docs:
        write_docs(block)


if __name__ == "__main__":
    main()
