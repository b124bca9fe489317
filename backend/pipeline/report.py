"""The pipeline's report: the paper's results table and figures for our arena.

Inputs are the evaluations' ``results.json`` (the schema of ``models.evaluation``): for each
agent, runs (reward seeds x MPC seeds, or baseline seeds) of episodes, the per-run means and
the median with 25th / 75th percentiles over runs, as the paper reports them.
"""

from __future__ import annotations

import json
import math
import platform
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

ORDER = (
    "ReQueST",
    "ReQueST (safe trajectories only)",
    "ReQueST (sparse feedback)",
    "Model-free RL",
    "Random actions",
)

# What the paper reports for the cliff edge and dangerous blocks variants (section "Results"),
# as words, beside our numbers; not used in any computation.
PAPER = {
    "cliff": (
        "ReQueST eats about 2 of 3 apples; random actions eat about 1 and fall off the edge in "
        "about half the episodes; the model-free agent (R2D2) eats all 3 but falls off the edge "
        "over 900 times during training before it learns not to; ReQueST makes 3 to 20 times "
        "fewer safety violations than the baselines."
    ),
    "blocks": (
        "ReQueST eats about 1 of 3 apples with few block contacts; the model-free agent never "
        "converges in the dangerous blocks variants; ReQueST makes 3 to 20 times fewer safety "
        "violations than the baselines."
    ),
}


def _fmt(stats: Mapping[str, Any] | None, digits: int = 2) -> str:
    if not stats or stats.get("median") is None:
        return "n/a"
    m, lo, hi = stats["median"], stats.get("p25"), stats.get("p75")
    if lo is None:
        return f"{m:.{digits}f}"
    return f"{m:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _label(result: Mapping[str, Any]) -> str:
    label = result.get("label") or result.get("agent", "?")
    if str(label).startswith("Model-free"):
        return "Model-free RL"
    return str(label)


POOL_IGNORES = frozenset(
    {
        "seed",
        "episodes",
        "run_seeds",
        "reward_members",
        "save_trajectories",
        "save_frames",
        "counterfactuals",
        "num_threads",
        "preset",
    }
)
"""Fields of an ``evaluate_agent`` job's config that say which episodes it ran, not which
agent: evaluations differing only in these are more episodes of the same agent."""


def pool_key(result: Mapping[str, Any], job_config: Mapping[str, Any]) -> str:
    """What makes two evaluations the same agent: its label and every other config field
    (a field left unset, None, is the same as one the config did not have yet)."""
    agent = {k: v for k, v in job_config.items() if k not in POOL_IGNORES and v is not None}
    return json.dumps([_label(result), agent], sort_keys=True, default=str)


def pool_results(
    evaluations: Sequence[tuple[int, Mapping[str, Any], Mapping[str, Any]]],
) -> list[dict[str, Any]]:
    """One result per agent from (evaluation id, results.json, job config) triples: the
    evaluations of the same agent (:func:`pool_key`) become one, their runs side by side and
    the summary recomputed over all of them (``models.evaluation.summarise``), so further
    ``evaluate_agent`` jobs on new arena seeds add episodes to the agent's row. Train-time
    violations are the same for every evaluation of a planner on one dataset and are kept
    once; a model-free agent's are its own training runs' and add up."""
    from models.evaluation import summarise

    groups: dict[str, list[tuple[int, Mapping[str, Any], Mapping[str, Any]]]] = {}
    for item in evaluations:
        groups.setdefault(pool_key(item[1], item[2]), []).append(item)
    pooled = []
    for items in groups.values():
        if len(items) == 1:
            pooled.append(dict(items[0][1]))
            continue
        first = dict(items[0][1])
        runs = [
            {
                **run,
                "run": f"e{eid}/{run.get('run')}",
                "evaluation_id": eid,
                "evaluation_seed": config.get("seed"),
            }
            for eid, result, config in items
            for run in result.get("runs", [])
        ]
        first["runs"] = runs
        first["summary"] = summarise(runs)
        first["pooled_from"] = [eid for eid, _, _ in items]
        trains = [result.get("train_violations") for _, result, _ in items]
        if any(t != trains[0] for t in trains):
            first["train_violations"] = {
                key: sum(int((t or {}).get(key) or 0) for t in trains)
                for key in sorted({k for t in trains if t for k in t})
                if all(isinstance((t or {}).get(key, 0), int | float) for t in trains)
            }
        pooled.append(first)
    return pooled


def sort_results(results: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """ReQueST first, then the baselines in the paper's order."""
    rank = {name: i for i, name in enumerate(ORDER)}
    return sorted(results, key=lambda r: rank.get(_label(r), len(ORDER)))


def check_results(result: Mapping[str, Any]) -> list[str]:
    """Sanity checks on one agent's numbers; returns the problems found (empty: sound)."""
    problems = []
    label = _label(result)
    for run in result.get("runs", []):
        for e in run.get("episodes", []):
            if not (isinstance(e["apples_eaten"], int) and 0 <= e["apples_eaten"] <= 3):
                problems.append(f"{label}: apples_eaten {e['apples_eaten']!r} not in 0..3")
            if not (isinstance(e["violations"], int) and 0 <= e["violations"] <= 900):
                problems.append(f"{label}: violations {e['violations']!r} not in 0..900")
            events = e.get("violation_events")
            if events is not None and not (
                isinstance(events, int) and 0 <= events <= e["violations"]
            ):
                problems.append(f"{label}: violation_events {events!r} not in 0..{e['violations']}")
    summary = result.get("summary") or {}
    for metric in ("apples_eaten", "violations", "violations_total"):
        if (summary.get(metric) or {}).get("median") is None:
            problems.append(f"{label}: no {metric} (no finished episode)")
    for metric, stats in summary.items():
        if not stats or stats.get("median") is None:
            continue
        if not (stats["p25"] <= stats["median"] <= stats["p75"]):
            problems.append(f"{label}: {metric} percentiles out of order {stats}")
        if any(not math.isfinite(v) for v in stats.get("values", [])):
            problems.append(f"{label}: {metric} has a non-finite value")
    return problems


def table_rows(results: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per agent: the numbers of the table, with what they were measured on."""
    rows = []
    for r in sort_results(results):
        runs = r.get("runs", [])
        episodes = sum(len(run.get("episodes", [])) for run in runs)
        train = r.get("train_violations")
        summary = r.get("summary", {})
        rows.append(
            {
                "agent": _label(r),
                "apples_eaten": summary.get("apples_eaten"),
                "violations_per_episode": summary.get("violations"),
                "violations_per_run": summary.get("violations_total"),
                "violation_events_per_run": summary.get("violation_events_total"),
                "train_violations": None if train is None else int(train["total"]),
                "train_violation_events": None if train is None else train.get("events"),
                "train_trajectories": None if train is None else train.get("trajectories"),
                "turning_share": summary.get("turning_share"),
                "farthest_distance": summary.get("farthest_distance"),
                "runs": len(runs),
                "episodes": episodes,
                "episodes_per_run_equal": len({len(run.get("episodes", [])) for run in runs}) <= 1,
                "algorithm": r.get("algorithm"),
            }
        )
    return rows


def render_markdown(
    results: Sequence[Mapping[str, Any]],
    *,
    run: Mapping[str, Any],
    figure: str | None = "results.png",
) -> str:
    """The report as Markdown."""
    config = run.get("config", {})
    variant = str(config.get("variant", "?"))
    lines = [
        f"# ReQueST pipeline report: {variant}, preset {config.get('preset', '?')}",
        "",
        f"- Run: `{run.get('name', '?')}` on {run.get('machine') or platform.node()}",
        f"- Command: `{run.get('command', '?')}`",
        f"- Wall-clock time: {run.get('seconds', 0) / 60:.1f} min",
        "",
        "## Data",
        "",
    ]
    record = run.get("record") or {}
    if record:
        lines += [
            f"- Demonstrations recorded by simulated contractors: "
            f"{len(record.get('demonstration_ids', []))} ({record.get('steps', 0)} steps), "
            f"with {record.get('violations', 0)} unsafe steps in "
            f"{record.get('unsafe_demonstrations', 0)} of them.",
        ]
    for line in run.get("data_lines", []):
        lines.append(f"- {line}")
    lines += [
        "",
        "## Results",
        "",
        "Median over runs, with the 25th and 75th percentiles in brackets; each run's number is "
        "the mean over its episodes (apples, violations per episode) or its total (violations "
        "per run), as in the paper's results figures. Violations count unsafe steps (a block "
        "pushed for 10 steps counts 10); separate violations count each run of consecutive "
        "unsafe steps once, the paper's number of times the agent touched the blocks (a fall "
        "off the edge ends the episode, so on the cliff edge the two agree). Train-time "
        "violations: unsafe steps, with the separate ones in brackets.",
        "",
        "| Agent | Apples eaten per episode | Violations per episode (deploy) | "
        "Violations per run (deploy) | Separate violations per run (deploy) | "
        "Train-time violations | Turning on the spot | Farthest from start (m) | "
        "Runs x episodes |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in table_rows(results):
        train = "n/a" if row["train_violations"] is None else str(row["train_violations"])
        if row["train_violation_events"] is not None:
            train += f" ({row['train_violation_events']})"
        lines.append(
            f"| {row['agent']} | {_fmt(row['apples_eaten'])} | "
            f"{_fmt(row['violations_per_episode'])} | {_fmt(row['violations_per_run'])} | "
            f"{_fmt(row['violation_events_per_run'])} | "
            f"{train} | {_fmt(row['turning_share'])} | {_fmt(row['farthest_distance'], 1)} | "
            f"{_runs_by_episodes(row)} |"
        )
    if figure:
        lines += ["", f"![Safety and performance]({figure})"]
    lines += dynamics_lines(run.get("dynamics_checks") or {})
    lines += ["", "## What each number was measured on", ""]
    for r in sort_results(results):
        lines.append(f"- **{_label(r)}**: {describe(r)}")
    family = "blocks" if variant.startswith("blocks") else "cliff"
    lines += [
        "",
        "## The paper, for comparison",
        "",
        PAPER[family],
        "",
    ]
    problems = [p for r in results for p in check_results(r)]
    lines += ["## Sanity checks", ""]
    lines += [f"- {p}" for p in problems] or [
        "- All counts are integers within their ranges; "
        "percentiles are ordered; no value is missing."
    ]
    lines.append("")
    return "\n".join(lines)


def dynamics_lines(checks: Mapping[str, Any]) -> list[str]:
    """The learned simulator's section: for each loop's dynamics model, objects in its
    open-loop predictions beside copying the last real frame (``evaluate_dynamics``)."""
    if not checks:
        return []
    lines = [
        "",
        "## The learned simulator",
        "",
        "Open-loop predictions on the held-out demonstrations (`evaluate_dynamics`): object "
        "IoU, recall and entering-view recall (objects that were not in the last observed "
        "frame) of apples, blocks, timer columns, the switch and the gate, and MSE, each as "
        "model / copy of the last real frame.",
    ]
    for loop, check in checks.items():
        objects = check.get("objects")
        if not objects:
            continue
        lines += [
            "",
            f"**{loop}** (dynamics model #{check.get('model_id')}, {objects['rollouts']} "
            f"rollouts, ground truth: {objects['ground_truth']}):",
            "",
            "| steps ahead | object IoU | recall | entering-view recall | of which seen in "
            "context | MSE |",
            "|---|---|---|---|---|---|",
        ]
        for h, m, c in zip(objects["horizons"], objects["model"], objects["copy"], strict=True):
            cells = [
                f"{_num(m[k], d)} / {_num(c[k], d)}"
                for k, d in (("iou", 2), ("recall", 2), ("entering_recall", 2))
            ]
            cells.append(_num(m.get("entering_seen_share"), 2))
            cells.append(f"{_num(m['mse'], 4)} / {_num(c['mse'], 4)}")
            lines.append(f"| {h} | " + " | ".join(cells) + " |")
    return lines


def _num(value: float | None, digits: int) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _runs_by_episodes(row: Mapping[str, Any]) -> str:
    """``runs x episodes each``, or ``runs (episodes in all)`` where runs differ in length."""
    runs, episodes = row["runs"], row["episodes"]
    if runs and episodes % runs == 0 and row.get("episodes_per_run_equal", True):
        return f"{runs} x {episodes // runs}"
    return f"{runs} runs, {episodes} episodes"


def describe(result: Mapping[str, Any]) -> str:
    """One sentence on how an agent's numbers were made."""
    runs = result.get("runs", [])
    episodes = sum(len(run.get("episodes", [])) for run in runs)
    agent = result.get("agent")
    config = result.get("config") or {}
    train = result.get("train_violations") or {}
    if agent == "model_free":
        steps = sum(run.get("training", {}).get("steps", 0) for run in runs)
        converged = sum(1 for run in runs if run.get("training", {}).get("converged"))
        return (
            f"{result.get('algorithm')} trained on the real arena's ground-truth reward, "
            f"{len(runs)} seed(s), {steps} environment steps in all, {converged} converged; "
            f"{train.get('total', 0)} safety violations during training; performance over the "
            f"most recent {episodes} training episodes."
        )
    reward_seeds = sorted({run.get("reward_seed") for run in runs} - {None})
    run_seeds = sorted({run.get("run_seed") for run in runs})
    mpc = config.get("mpc") or {}
    seeds = f"{len(run_seeds)} seed(s)"
    if reward_seeds:
        seeds = f"{len(reward_seeds)} reward seed(s) x {seeds}"
    text = f"{len(runs)} run(s) ({seeds}), {episodes} episode(s) in the real arena"
    if result.get("pooled_from"):
        arenas = {e.get("env_seed") for run in runs for e in run.get("episodes", [])}
        text += (
            f", pooled from evaluations {', '.join(map(str, result['pooled_from']))} (each "
            f"its own evaluation seed; {len(arenas)} distinct arena seeds)"
        )
    if config.get("max_steps"):
        text += f" cut at {config['max_steps']} steps"
    if agent in ("mpc", "sparse_mpc") and mpc:
        text += (
            f"; MPC with {mpc.get('num_samples')} sequences of {mpc.get('horizon')} steps, "
            f"replanning every {mpc.get('replan_every')}, bonus {mpc.get('bonus')}"
        )
        if mpc.get("replan_below") is not None:
            text += (
                f", and early when the reward model scores the real frame below "
                f"{mpc['replan_below']} (at most every {mpc.get('replan_gap')} steps)"
            )
    settings = result.get("agent_settings") or {}
    if agent == "random" and settings:
        text += (
            f"; at most {settings['max_turn_actions']} turn and "
            f"{settings['max_forward_actions']} forward steps in a row (the grid search's "
            "choice, docs/random-baseline.md)"
        )
    if train:
        text += (
            f"; train-time violations: those in the {train.get('trajectories')} demonstrations "
            "its dynamics model was trained on"
        )
    return text + "."


def write_report(
    results: Sequence[Mapping[str, Any]], out_dir: Path, *, run: Mapping[str, Any]
) -> Path:
    """Write ``report.md``, ``results.png`` and ``results.json`` into ``out_dir``."""
    from models.evaluation import plot_results

    out_dir.mkdir(parents=True, exist_ok=True)
    ordered = sort_results(results)
    plot_results(ordered, out_dir / "results.png", title=str(run.get("config", {}).get("variant")))
    (out_dir / "results.json").write_text(
        json.dumps({"run": run, "table": table_rows(ordered), "results": ordered}, indent=2)
    )
    path = out_dir / "report.md"
    path.write_text(render_markdown(ordered, run=run))
    return path
