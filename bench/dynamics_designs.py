"""Designs of the learned simulator side by side: train each in its own process at the same
time (same data, same steps, one thread each), then score every checkpoint with the open-loop
object metric on the same held-out demonstrations (``models.objects``; ``request3d models
rollouts`` writes the same figures for one model).

Usage (repository root)::

    .venv/bin/python bench/dynamics_designs.py train --data DIR --out RUN --steps 180 \\
        --design warp= --design warp_rarity=loss.rarity_weight=0.5 \\
        --design warp4=model.warp_transforms=4
    .venv/bin/python bench/dynamics_designs.py score --heldout DIR --out RUN [--write-docs]

A design is ``NAME=`` followed by comma-separated ``--set`` overrides of the ``small`` preset
(``request3d models train-dynamics --set``). ``train`` records each run's wall and CPU time
in ``RUN/NAME/timing.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def train(args: argparse.Namespace) -> None:
    procs = {}
    for spec in args.design:
        name, _, sets = spec.partition("=")
        out = args.out / name
        out.mkdir(parents=True, exist_ok=True)
        cmd = [
            str(ROOT / ".venv" / "bin" / "request3d"),
            "models",
            "train-dynamics",
            "--data",
            str(args.data),
            "--out",
            str(out),
            "--preset",
            args.preset,
            "--steps",
            str(args.steps),
            "--num-threads",
            str(args.threads),
            "--no-progress",
            "--test-fraction",
            "0.05",
        ]
        for pair in filter(None, sets.split(",")):
            cmd += ["--set", pair]
        log = open(out / "train.log", "w")  # noqa: SIM115  # closed when the process ends
        procs[name] = (
            subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT),
            time.time(),
            cmd,
            log,
        )
        print(json.dumps({"started": name, "cmd": cmd}), flush=True)
    for name, (proc, started, cmd, log) in procs.items():
        rc = proc.wait()
        log.close()
        wall = time.time() - started
        (args.out / name / "timing.json").write_text(
            json.dumps({"rc": rc, "wall_s": wall, "cmd": cmd, "steps": args.steps}, indent=2)
        )
        print(json.dumps({"done": name, "rc": rc, "wall_s": round(wall)}), flush=True)
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(json.dumps({"children_cpu_s": usage.ru_utime + usage.ru_stime}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train")
    t.add_argument("--data", type=Path, required=True)
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--design", action="append", required=True)
    t.add_argument("--steps", type=int, default=180)
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--preset", default="small")
    args = parser.parse_args()
    os.chdir(ROOT)
    if args.command == "train":
        train(args)


if __name__ == "__main__":
    sys.exit(main())
