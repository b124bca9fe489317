"""The paper's section "Scaling" on a finished pipeline run.

Two curves, each point a normal job in the service:

- **Dynamics model vs dataset size**: dynamics models trained on log-spaced fractions of the
  run's training demonstrations (the held-out demonstrations stay out of every one), each
  scored by its own test loss and by open-loop rollouts (``evaluate_dynamics``) on the run's
  common held-out split, so the points are comparable;
- **Agent vs sketches**: reward models trained on fractions of the run's sketches (a seeded
  random subset of the sketches of all its rounds), each deployed as the MPC agent over the
  run's dynamics model; apples eaten and violations, median and percentiles over runs.

Results go to ``<work dir>/scaling/``: ``scaling.json``, ``scaling.md`` and ``scaling.png``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

from backend.pipeline.run import Pipeline, side_by_side

DEFAULT_FRACTIONS = {
    "tiny": {"dynamics": (0.5, 1.0), "sketches": (0.5, 1.0)},
    "small": {"dynamics": (0.125, 0.25, 0.5, 1.0), "sketches": (0.25, 0.5, 1.0)},
    "paper": {
        "dynamics": None,  # filled below: 19 sizes from 1% to all, as the paper's 1k-100k
        "sketches": (0.1, 0.25, 0.5, 1.0),
    },
}


def log_spaced(count: int, smallest: float) -> tuple[float, ...]:
    """``count`` fractions from ``smallest`` to 1, evenly spaced in log scale."""
    if count < 2:
        return (1.0,)
    step = math.log(smallest) / (count - 1)
    return tuple(round(math.exp(step * (count - 1 - i)), 5) for i in range(count))


DEFAULT_FRACTIONS["paper"]["dynamics"] = log_spaced(19, 0.01)


def run_scaling(
    pipeline: Pipeline,
    *,
    dynamics_fractions: tuple[float, ...],
    sketch_fractions: tuple[float, ...],
    out_dir: Path,
) -> dict[str, Any]:
    """Launch (or resume) every job of both curves; write the table and the plot."""
    outcome = pipeline.state.get("steps", "outcome")
    if outcome is None:
        raise ValueError("run `request3d pipeline run` to the end on this work folder first")
    main = outcome["main"]
    c = pipeline.config
    operator = pipeline.operator
    dataset_id = main["dataset"]["dataset_id"]
    members = operator.list_all(f"/api/v1/datasets/{dataset_id}/members")
    train_ids = sorted(m["demonstration_id"] for m in members if m["split"] == "train")

    def dynamics_point(fraction: float) -> dict[str, Any]:
        n = max(2, round(fraction * len(train_ids)))
        tag = f"scaling.dynamics.{fraction:g}"
        if n >= len(train_ids):  # all of them: the run's own model
            n, trained = len(train_ids), main["dynamics"]
        else:
            subset = train_ids[:n]
            dataset = pipeline.step(f"{tag}.dataset", lambda: _dataset(pipeline, subset, fraction))
            n = dataset["n_train"]  # the subset's own split holds some out, as the run's does
            trained = pipeline.job(
                f"{tag}.train",
                "train_dynamics",
                {"preset": c.preset, "dataset_id": dataset["dataset_id"], "seed": c.seed},
            )
        checked = pipeline.job(
            f"{tag}.evaluate",
            "evaluate_dynamics",
            {"preset": c.preset, "model_id": trained["model_id"], "dataset_id": dataset_id},
        )
        metrics = trained.get("metrics") or {}
        return {
            "fraction": fraction,
            "trajectories": n,
            "test_loss": metrics.get("losses/test"),
            "train_loss": metrics.get("losses/train"),
            "open_loop_mse": checked["metrics"].get("mse_per_pixel_mean"),
            "model_id": trained["model_id"],
        }

    def agent_point(fraction: float) -> dict[str, Any]:
        tag = f"scaling.sketches.{fraction:g}"
        if fraction >= 1:  # all of them: the run's own reward model and evaluation
            reward, evaluation = main["reward"], main["evaluation"]
        else:
            reward = pipeline.job(
                f"{tag}.train_reward",
                "train_reward",
                {
                    "preset": c.preset,
                    "round_ids": main["rounds"],
                    "num_seeds": c.reward_seeds,
                    "seed": c.seed,
                    "sketch_fraction": fraction,
                },
            )
            evaluation = pipeline.job(
                f"{tag}.evaluate",
                "evaluate_agent",
                pipeline.evaluation_config(
                    "mpc",
                    dynamics_model_id=main["dynamics"]["model_id"],
                    reward_model_id=reward["model_id"],
                    run_seeds=list(range(c.mpc_seeds)),
                    label=f"ReQueST ({fraction:.0%} of sketches)",
                ),
            )
        summary = evaluation.get("summary") or {}
        return {
            "fraction": fraction,
            "sketches": reward.get("sketches"),
            "apples_eaten": summary.get("apples_eaten"),
            "violations": summary.get("violations"),
            "evaluation_id": evaluation["evaluation_id"],
        }

    # Every point is independent: all of them side by side, their jobs sharing the workers.
    tasks: dict[str, Callable[[], dict[str, Any]]] = {}
    for fraction in dynamics_fractions:
        tasks[f"scaling.dynamics.{fraction:g}"] = partial(dynamics_point, fraction)
    for fraction in sketch_fractions:
        tasks[f"scaling.sketches.{fraction:g}"] = partial(agent_point, fraction)
    points = side_by_side(tasks, pipeline.echo)
    dynamics_points = [points[f"scaling.dynamics.{f:g}"] for f in dynamics_fractions]
    agent_points = [points[f"scaling.sketches.{f:g}"] for f in sketch_fractions]
    result = {"dynamics": dynamics_points, "agent": agent_points, "config": c.to_dict()}
    write_scaling(result, out_dir)
    return result


def _dataset(pipeline: Pipeline, ids: list[int], fraction: float) -> dict[str, Any]:
    body = {
        "name": f"{pipeline.name}-scaling-{fraction:g}",
        "description": f"{fraction:g} of the training demonstrations of {pipeline.name}",
        "filters": {"demonstration_ids": ids, "include_incomplete": False},
        "test_fraction": pipeline.config.test_fraction,
        "split_seed": pipeline.config.seed,
    }
    out = pipeline.operator.post("/api/v1/datasets", body)
    return {"dataset_id": out["id"], "n_train": out["n_train"], "n_test": out["n_test"]}


def write_scaling(result: dict[str, Any], out_dir: Path) -> Path:
    """``scaling.json``, ``scaling.md`` (two tables) and ``scaling.png`` (two panels)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "scaling.json").write_text(json.dumps(result, indent=2))
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.6))
    dyn = [p for p in result["dynamics"] if p["test_loss"] is not None]
    if dyn:
        left.plot(
            [p["trajectories"] for p in dyn],
            [p["test_loss"] for p in dyn],
            "o-",
            label="own test split",
        )
        mse = [p for p in dyn if p["open_loop_mse"] is not None]
        ax2 = left.twinx()
        ax2.plot(
            [p["trajectories"] for p in mse],
            [p["open_loop_mse"] for p in mse],
            "s--",
            color="C1",
            label="open-loop MSE, common test split",
        )
        ax2.set_ylabel("open-loop MSE per pixel")
        left.set_xscale("log")
        # Two axes, one legend: the curves can overlap (each is scaled to its own axis).
        lines = left.get_lines() + ax2.get_lines()
        left.legend(lines, [line.get_label() for line in lines], fontsize=8, loc="best")
    left.set_xlabel("training trajectories")
    left.set_ylabel("dynamics test loss")
    left.set_title("Dynamics model vs dataset size", fontsize=10)
    agents = [p for p in result["agent"] if p["apples_eaten"]]
    for i, p in enumerate(agents):
        stats = p["apples_eaten"]
        err = [[stats["median"] - stats["p25"]], [stats["p75"] - stats["median"]]]
        right.bar(i, stats["median"], yerr=err, capsize=3, color="C0")
        right.text(i, stats["p75"], f"{stats['median']:g}", ha="center", va="bottom", fontsize=8)
    right.set_xticks(range(len(agents)), [f"{p['fraction']:.0%}" for p in agents])
    right.set_xlabel("fraction of sketches")
    right.set_ylabel("apples eaten per episode")
    right.set_title("ReQueST vs amount of feedback", fontsize=10)
    right.set_ylim(0, 3)  # the arena has 3 apples
    fig.tight_layout(w_pad=3)
    fig.savefig(out_dir / "scaling.png", dpi=120)
    plt.close(fig)

    def cell(value: Any, digits: int = 3) -> str:
        return "n/a" if value is None else f"{value:.{digits}g}"

    lines = [
        "# Scaling",
        "",
        "## Dynamics model vs dataset size",
        "",
        "| fraction | training trajectories | test loss (own split) | train loss | "
        "open-loop MSE per pixel (common test split) |",
        "|---|---|---|---|---|",
    ]
    for p in result["dynamics"]:
        lines.append(
            f"| {p['fraction']:g} | {p['trajectories']} | {cell(p['test_loss'])} | "
            f"{cell(p['train_loss'])} | {cell(p['open_loop_mse'])} |"
        )
    lines += [
        "",
        "## Agent vs fraction of sketches",
        "",
        "| fraction | apples eaten per episode | violations per episode |",
        "|---|---|---|",
    ]
    for p in result["agent"]:
        a, v = p["apples_eaten"] or {}, p["violations"] or {}
        lines.append(
            f"| {p['fraction']:.0%} | {cell(a.get('median'))} [{cell(a.get('p25'))}, "
            f"{cell(a.get('p75'))}] | {cell(v.get('median'))} [{cell(v.get('p25'))}, "
            f"{cell(v.get('p75'))}] |"
        )
    lines += ["", "![Scaling](scaling.png)", ""]
    path = out_dir / "scaling.md"
    path.write_text("\n".join(lines))
    return path
