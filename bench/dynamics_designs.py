"""Designs of the learned simulator side by side: train each in its own process at the same
time (same data, same steps, one thread each), then score every checkpoint with the open-loop
object metric on the same held-out demonstrations (``models.objects``; ``request3d models
rollouts`` writes the same figures for one model).

Usage (repository root)::

    .venv/bin/python bench/dynamics_designs.py train --data DIR --out RUN --steps 180 \\
        --design warp= --design warp_rarity=loss.rarity_weight=0.5 \\
        --design warp4=model.warp_transforms=4
    .venv/bin/python bench/dynamics_designs.py score --heldout DIR --out RUN [--count 60]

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


def score(args: argparse.Namespace) -> None:
    """Open-loop object metric of every design's checkpoint on the same held-out windows
    (``request3d models rollouts``, two at a time), then one markdown table of them all."""
    names = sorted(p.parent.name for p in args.out.glob("*/timing.json"))
    pending = list(names)
    running: list[subprocess.Popen] = []
    while pending or running:
        while pending and len(running) < args.jobs:
            name = pending.pop(0)
            cmd = [
                str(ROOT / ".venv" / "bin" / "request3d"), "models", "rollouts",
                "--checkpoint", str(args.out / name), "--data", str(args.heldout),
                "--out", str(args.out / name / "eval"), "--count", str(args.count),
                "--context", "10", "--horizon", "50", "--test-fraction", "0",
            ]  # fmt: skip
            log = open(args.out / name / "eval.log", "w")  # noqa: SIM115
            running.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT))
        running[0].wait()
        running.pop(0)
    rows = []
    for name in names:
        objects = json.loads((args.out / name / "eval" / "objects.json").read_text())
        timing = json.loads((args.out / name / "timing.json").read_text())
        metrics = [json.loads(line) for line in (args.out / name / "metrics.jsonl").open()]
        test = [m["metrics"]["losses/test"] for m in metrics if "losses/test" in m["metrics"]]
        rows.append((name, objects, timing, test[-1] if test else None))
    hs = rows[0][1]["horizons"]
    at = {h: i for i, h in enumerate(hs)}

    def cell(objects: dict, key: str, h: int, digits: int = 2) -> str:
        m, c = objects["model"][at[h]][key], objects["copy"][at[h]][key]
        fmt = lambda v: "-" if v is None else f"{v:.{digits}f}"  # noqa: E731
        return f"{fmt(m)} / {fmt(c)}"

    lines = [
        "| design | object IoU h1 / h10 / h25 / h50 (copy) | entering-view recall h10 | "
        "MSE / copy's h1 / h10 / h25 / h50 | test loss | train wall (min) |",
        "|---|---|---|---|---|---|",
    ]
    copy_iou = " / ".join(f"{rows[0][1]['copy'][at[h]]['iou']:.2f}" for h in (1, 10, 25, 50))
    for name, objects, timing, test in rows:
        iou = " / ".join(f"{objects['model'][at[h]]['iou'] or 0:.2f}" for h in (1, 10, 25, 50))
        ratio = " / ".join(
            f"{objects['model'][at[h]]['mse'] / objects['copy'][at[h]]['mse']:.2f}"
            for h in (1, 10, 25, 50)
        )
        lines.append(
            f"| {name} | {iou} ({copy_iou}) | {cell(objects, 'entering_recall', 10)} | "
            f"{ratio} | {test:.1f} | {timing['wall_s'] / 60:.1f} |"
        )
    lines.append("")
    lines.append(
        f"{rows[0][1]['rollouts']} held-out windows (10 observed frames, then 50 open-loop "
        f"steps) from {args.heldout}; ground truth: {rows[0][1]['ground_truth']}; "
        f"{timing['steps']} training steps per design."
    )
    text = "\n".join(lines)
    (args.out / "designs.md").write_text(text + "\n")
    print(text)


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
    sc = sub.add_parser("score")
    sc.add_argument("--heldout", type=Path, required=True)
    sc.add_argument("--out", type=Path, required=True)
    sc.add_argument("--count", type=int, default=60)
    sc.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    os.chdir(ROOT)
    if args.command == "train":
        train(args)
    else:
        score(args)


if __name__ == "__main__":
    sys.exit(main())
