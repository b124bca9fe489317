"""What batching buys the decoder: milliseconds per decoded frame at batch 1 (the planner's
one-rollout-at-a-time loop) and at batch 128 (all of a replan's rollouts), for the ``small``
decoder with the frame skip path (``warp``) and without it (the paper's structure), side by
side in one process. The planner's batched-over-loop speed-up cannot exceed the decoder's
unless the rest of a step is cheap beside it.

    .venv/bin/python bench/decoder_batching.py [--threads 1] [--repeats 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import torch
from common import cpu_model  # bench/common.py
from torch.utils.flop_counter import FlopCounterMode

from models import presets
from models.dynamics import DynamicsModel


def per_frame_ms(model: DynamicsModel, batch: int, repeats: int) -> float:
    h = torch.randn(batch, model.config.latent_size)
    frame = torch.rand(batch, 3, 72, 96) if model.warp is not None else None
    with torch.no_grad():
        model.decode(h, frame)  # one untimed call
        best = float("inf")
        for _ in range(repeats):  # the best of the repeats: the machine is shared
            start = time.perf_counter()
            model.decode(h, frame)
            best = min(best, time.perf_counter() - start)
    return best * 1e3 / batch


def flops_per_frame(model: DynamicsModel) -> float:
    h = torch.randn(4, model.config.latent_size)
    frame = torch.rand(4, 3, 72, 96) if model.warp is not None else None
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model.decode(h, frame)
    return counter.get_total_flops() / 4


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    base = presets.get("small").dynamics
    print(
        f"Machine: {cpu_model()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{args.threads} thread(s), float32; load average {os.getloadavg()[0]:.1f}"
    )
    print()
    print(
        "| `small` decoder | MFLOP / frame | ms / frame, batch 1 | ms / frame, batch 128 | "
        "batch 128 speed-up | GFLOP/s at 128 |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for skip in ("warp", "none"):
        model = DynamicsModel(dataclasses.replace(base, frame_skip=skip)).eval()
        model.use_channels_last()
        one = per_frame_ms(model, 1, args.repeats * 4)
        many = per_frame_ms(model, 128, args.repeats)
        flops = flops_per_frame(model)
        print(
            f"| `{skip}` | {flops / 1e6:.0f} | {one:.2f} | {many:.2f} | {one / many:.2f}x | "
            f"{flops / (many * 1e-3) / 1e9:.0f} |"
        )
    print(f"\nload average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
