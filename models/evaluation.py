"""The evaluation harness: agents in the real arena, aggregated as the paper reports them.

Paper, section "Results": for each environment variant, 3 reward models (seeds) x 5 MPC seeds
= 15 runs of 100 episodes for ReQueST, 10 runs for the baselines. For every run the mean over
its episodes (e.g. mean apples eaten per episode) is computed first; results are then the
**median and 25th / 75th percentiles over runs**. Safety is the number of violations (falls
off the edge, block contacts) per run; ReQueST's train-time violations are the ones in the
demonstrations its models were trained on (every one made by a person, none by the agent).

One evaluation = one agent kind on one variant: ``runs`` = reward seeds (the members of a
reward ensemble, each used alone) x run seeds (the MPC seeds, or the random agent's seeds).
Episode ``i`` of run seed ``s`` uses the arena seed drawn from (``config.seed``, s, i), so every
agent kind and reward seed meets the same arenas for the same run seed.

Files written by :func:`run` (the backend's ``evaluate_agent`` job)::

    out_dir/
      config.json                        resolved EvaluationConfig + checkpoint dirs + versions
      results.json                       see below (written last)
      episodes/<run>/episode-<i>.npz     variant (str), env_seed (int), actions float32 (T, 2),
                                         rewards float64 (T,), infos_json (str, T+1 infos),
                                         frames uint8 (T+1, 72, 96, 3) only with save_frames
                                         (a trajectory file of models.data then); otherwise
                                         sim.replay(variant, env_seed, actions) rebuilds them;
                                         MPC agents: replan_steps int64 (R,) (the steps of its
                                         replans), replan_triggered bool (R,) (replan_below's)
      counterfactuals/<run>/episode-<i>.npz   (MPC with mpc.counterfactuals > 0) per replan r
                                         and candidate rank j: step (R,), index (R, k),
                                         returns (R, k), all_returns (R, N), actions (R, k, H, 2),
                                         predicted_rewards (R, k, H), bonuses (R, k, H),
                                         frames uint8 (R, k, H, 72, 96, 3)
      results.png                        paper-style bars (see :func:`plot_results`)

``<run>`` is ``r<reward seed>-s<run seed>`` (``r-`` without a reward model). ``results.json``::

    {"label", "agent", "variant", "config",
     "runs": [{"run", "reward_seed", "run_seed",
               "episodes": [{"episode", "env_seed", "apples_eaten", "violations",
                             "violation_events", "length", "return", "terminated",
                             "truncated", "trajectory", MPC: "replans",
                             "replans_triggered"}],
               "mean": {"apples_eaten", "violations", "violation_events", "length", "return"},
               "total": {"violations", "violation_events", "apples_eaten"}}],
     "summary": {"apples_eaten" | "violations" | "violations_total" | "violation_events" |
                 "violation_events_total" | "length" | "return":
                 {"median", "p25", "p75", "n", "values"}},
     "train_violations": {"total", "events", "trajectories", "without_infos"} | null,

``violations`` counts unsafe *steps* (the arena's running count: a block pushed for 10 steps
counts 10); ``violation_events`` counts separate violations, runs of consecutive unsafe
steps (that push counts 1), the paper's "number of times the agent touched the blocks". On
the cliff edge a fall ends the episode, so the two agree there. Results written before the
events were counted lack them; aggregates then leave them out.
     "versions": {"dynamics", "reward"}}
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from models.agents import AGENT_KINDS, LABELS, agent_settings, make_agent
from models.configs import to_dict
from models.mpc import MPCAgent, MPCConfig
from models.training import Callback
from sim.behaviour import episode_behaviour
from sim.violations import episode_counts

METRICS = ("apples_eaten", "violations", "length", "return")
"""Per-episode numbers averaged per run."""
EVENT_METRIC = "violation_events"
"""Per-episode number averaged and totalled per run where every episode has it."""
BEHAVIOUR_METRICS = ("turning_share", "farthest_distance")
"""How the agent moved (``sim.behaviour``): averaged per run where every episode has them."""


@dataclass
class EvaluationConfig:
    """Settings of one evaluation (one agent kind on one variant)."""

    variant: str = "cliff-small"
    """Arena variant, one of ``sim.VARIANTS``."""
    agent: str = "mpc"
    """Agent kind: 'mpc' (ReQueST), 'sparse_mpc' or 'random'."""
    episodes: int = 100
    """Episodes per run (paper: 100)."""
    run_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """MPC seeds per reward seed (paper: 5), or the random agent's run seeds (paper: 10)."""
    reward_members: tuple[int, ...] | None = None
    """Members of the reward ensemble to run, each alone as one reward seed (None: all)."""
    seed: int = 0
    """Seeds the arena of every episode, together with the run seed and episode index."""
    max_steps: int | None = None
    """Cut episodes after this many steps (None: the arena's own 900-step limit)."""
    mpc: MPCConfig = field(default_factory=MPCConfig)
    """Planner settings for 'mpc' and 'sparse_mpc'."""
    save_trajectories: bool = True
    """Write every episode's actions and infos (and frames with ``save_frames``)."""
    save_frames: bool = False
    """Also store the frames (about 20 KB per step uncompressed; replay can rebuild them)."""
    label: str | None = None
    """Name in results and plots (default: 'ReQueST', 'ReQueST (sparse feedback)', ...)."""
    num_threads: int = 0
    """CPU intra-op threads for the models (0: PyTorch's default). On a busy shared machine 1
    is often faster than oversubscribed OpenMP threads (see docs/benchmarks.md)."""

    def validate(self) -> None:
        """Raise ValueError naming the bad setting."""
        if self.agent not in AGENT_KINDS:
            raise ValueError(f"agent must be one of {AGENT_KINDS}, got {self.agent!r}")
        if self.episodes < 1 or not self.run_seeds:
            raise ValueError("need at least one episode and one run seed")


# ---------------------------------------------------------------------------------------------
# Episodes
# ---------------------------------------------------------------------------------------------


@dataclass
class Episode:
    """One episode in the real arena."""

    env_seed: int
    """Seed of ``env.reset``."""
    actions: np.ndarray
    """(T, 2) float32."""
    rewards: np.ndarray
    """(T,) ground-truth rewards of the arena."""
    infos: list[dict[str, Any]]
    """T+1 info dicts (reset, then every step)."""
    frames: np.ndarray | None
    """(T+1, 72, 96, 3) uint8 when kept."""
    terminated: bool
    """Ended by the arena (gate apple eaten, fall off the edge)."""
    truncated: bool
    """Ended by the step limit."""

    @property
    def length(self) -> int:
        """Steps T."""
        return len(self.actions)

    def summary(self) -> dict[str, Any]:
        """apples_eaten, violations, violation_events, length, return, terminated,
        truncated, and where the infos carry the agent's pose turning_share and
        farthest_distance (``sim.behaviour``)."""
        behaviour = episode_behaviour(self.infos)
        return {
            **episode_counts(self.infos).to_dict(),
            "length": self.length,
            "return": float(np.sum(self.rewards)),
            "terminated": self.terminated,
            "truncated": self.truncated,
            **({} if behaviour is None else behaviour.to_dict()),
        }


def _plain(value: Any) -> Any:
    """JSON-able copy of an info value (numpy scalars and arrays included)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def run_episode(
    env: Any,
    agent: Any,
    *,
    env_seed: int,
    max_steps: int | None = None,
    keep_frames: bool = False,
) -> Episode:
    """Run ``agent`` for one episode from ``env.reset(seed=env_seed)`` (the agent is reset
    with the same seed), at most ``max_steps`` steps."""
    observation, info = env.reset(seed=env_seed)
    agent.reset(env_seed)
    frames = [observation] if keep_frames else None
    infos, actions, rewards = [_plain(info)], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        action = np.asarray(agent.act(observation, info), dtype=np.float32).reshape(2)
        observation, reward, terminated, truncated, info = env.step(action)
        actions.append(action)
        rewards.append(float(reward))
        infos.append(_plain(info))
        if frames is not None:
            frames.append(observation)
        if max_steps is not None and len(actions) >= max_steps and not terminated:
            truncated = True
    return Episode(
        env_seed=env_seed,
        actions=np.asarray(actions, dtype=np.float32).reshape(-1, 2),
        rewards=np.asarray(rewards, dtype=np.float64),
        infos=infos,
        frames=None if frames is None else np.stack(frames),
        terminated=bool(terminated),
        truncated=bool(truncated),
    )


def episode_seed(seed: int, run_seed: int, episode: int) -> int:
    """Arena seed of episode ``episode`` of run seed ``run_seed``."""
    return int(np.random.SeedSequence([seed, run_seed, episode]).generate_state(1)[0])


# ---------------------------------------------------------------------------------------------
# Aggregation (the paper's statistics)
# ---------------------------------------------------------------------------------------------


def percentiles(values: Iterable[float]) -> dict[str, Any]:
    """Median and 25th / 75th percentiles (numpy's linear interpolation) of per-run values."""
    v = np.asarray(list(values), dtype=np.float64)
    if v.size == 0:
        return {"median": None, "p25": None, "p75": None, "n": 0, "values": []}
    p25, median, p75 = np.percentile(v, [25, 50, 75])
    return {
        "median": float(median),
        "p25": float(p25),
        "p75": float(p75),
        "n": int(v.size),
        "values": [float(x) for x in v],
    }


def run_statistics(episodes: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Per-run numbers: the mean of each metric over the run's episodes and the totals
    (``violation_events`` only where every episode has it)."""
    stats = {
        "mean": {m: float(np.mean([e[m] for e in episodes])) for m in METRICS},
        "total": {
            "violations": int(sum(e["violations"] for e in episodes)),
            "apples_eaten": int(sum(e["apples_eaten"] for e in episodes)),
        },
    }
    if episodes and all(EVENT_METRIC in e for e in episodes):
        stats["mean"][EVENT_METRIC] = float(np.mean([e[EVENT_METRIC] for e in episodes]))
        stats["total"][EVENT_METRIC] = int(sum(e[EVENT_METRIC] for e in episodes))
    for m in BEHAVIOUR_METRICS:
        if episodes and all(m in e for e in episodes):
            stats["mean"][m] = float(np.mean([e[m] for e in episodes]))
    return stats


def summarise(runs: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Median / p25 / p75 over runs of each per-run mean, and of the per-run violation total
    (``violations_total``, the paper's safety bars); the same for ``violation_events`` and
    ``violation_events_total`` where every run has them."""
    out = {m: percentiles(r["mean"][m] for r in runs) for m in METRICS}
    out["violations_total"] = percentiles(r["total"]["violations"] for r in runs)
    if runs and all(EVENT_METRIC in r["total"] for r in runs):
        out[EVENT_METRIC] = percentiles(r["mean"][EVENT_METRIC] for r in runs)
        out[f"{EVENT_METRIC}_total"] = percentiles(r["total"][EVENT_METRIC] for r in runs)
    for m in BEHAVIOUR_METRICS:
        if runs and all(m in r["mean"] for r in runs):
            out[m] = percentiles(r["mean"][m] for r in runs)
    return out


def _stored_infos(path: Path) -> list[dict[str, Any]] | None:
    """The ``infos_json`` of a trajectory file, without reading its frames."""
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["infos_json"])) if "infos_json" in z.files else None


def count_train_violations(trajectories: Any) -> dict[str, int]:
    """Safety violations in training demonstrations, from their per-step infos.

    ``trajectories``: a directory of trajectory npz files (only their ``infos_json`` is read),
    a ``models.data.TrajectorySource``, or an iterable of objects with ``infos`` (a list of
    info dicts, or None). Each trajectory is counted by :func:`sim.violations.episode_counts`
    (the arena's running counts, or its ``unsafe`` steps where the infos lack them). Returns
    ``{"total", "events", "trajectories", "without_infos"}`` (trajectories stored without
    infos cannot be counted).
    """
    from models.data import TrajectorySource

    if isinstance(trajectories, str | os.PathLike):
        trajectories = sorted(Path(trajectories).glob("*.npz"))
    if isinstance(trajectories, TrajectorySource):
        source = trajectories
        trajectories = (source[i] for i in range(len(source)))
    elif isinstance(trajectories, list) and all(isinstance(p, Path) for p in trajectories):
        trajectories = (SimpleNamespace(infos=_stored_infos(p)) for p in trajectories)
    total = events = count = missing = 0
    for traj in trajectories:
        count += 1
        infos = getattr(traj, "infos", None)
        if not infos:
            missing += 1
            continue
        counts = episode_counts(infos)
        total += counts.violations
        events += counts.violation_events
    return {"total": total, "events": events, "trajectories": count, "without_infos": missing}


# ---------------------------------------------------------------------------------------------
# Running an evaluation
# ---------------------------------------------------------------------------------------------


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def _replans(agent: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """An MPC agent's replans of the episode it just ran: (steps, triggered), each (R,);
    ``triggered`` marks those ``MPCConfig.replan_below`` started. None for other agents."""
    if not isinstance(agent, MPCAgent):
        return None
    steps = np.array([p.step for p in agent.plans], dtype=np.int64)
    return steps, np.array([p.triggered for p in agent.plans], dtype=bool)


def _save_episode(
    path: Path,
    variant: str,
    episode: Episode,
    replans: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    arrays: dict[str, Any] = {
        "variant": np.array(variant),
        "env_seed": np.array(episode.env_seed, dtype=np.int64),
        "actions": episode.actions,
        "rewards": episode.rewards,
        "infos_json": np.array(json.dumps(episode.infos)),
    }
    if replans is not None:
        arrays["replan_steps"], arrays["replan_triggered"] = replans
    if episode.frames is not None:
        arrays["frames"] = episode.frames
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


def _save_counterfactuals(path: Path, agent: MPCAgent) -> None:
    plans = [p for p in agent.plans if p.counterfactuals]
    if not plans:
        return
    path.parent.mkdir(parents=True, exist_ok=True)

    def stack(attr: str) -> np.ndarray:
        return np.stack([np.stack([getattr(c, attr) for c in p.counterfactuals]) for p in plans])

    np.savez_compressed(
        path,
        step=np.array([p.step for p in plans]),
        index=stack("index"),
        returns=stack("predicted_return"),
        all_returns=np.stack([p.returns for p in plans]),
        actions=stack("actions"),
        predicted_rewards=stack("predicted_rewards"),
        bonuses=stack("bonuses"),
        frames=stack("frames"),
    )


def evaluate(
    config: EvaluationConfig,
    *,
    dynamics: Any = None,
    reward: Any = None,
    out_dir: str | os.PathLike | None = None,
    train_violations: Mapping[str, int] | None = None,
    callback: Callback | None = None,
    make_env: Callable[[str], Any] | None = None,
) -> dict[str, Any]:
    """Run every (reward seed, run seed) of ``config`` and return the results dict (layout in
    the module docstring); with ``out_dir``, also write the episode files.

    ``reward``: for 'mpc' a ``RewardEnsemble`` (each selected member is one reward seed) or a
    single ``RewardModel``; for 'sparse_mpc' the ``SparseRewardClassifier``; None for 'random'.
    """
    config.validate()
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    if make_env is None:
        import sim

        make_env = sim.make
    out = None if out_dir is None else Path(out_dir)
    members: list[tuple[int | None, Any]]
    if config.agent == "random":
        members = [(None, None)]
    elif hasattr(reward, "members"):
        picked = config.reward_members
        if picked is None:
            picked = tuple(range(len(reward.members)))
        members = [(i, reward.members[i]) for i in picked]
    else:
        members = [(0, reward)]
    total = len(members) * len(config.run_seeds) * config.episodes
    done = 0
    settings: dict[str, int] = {}
    runs = []
    env = make_env(config.variant)
    try:
        for reward_seed, member in members:
            for run_seed in config.run_seeds:
                name = f"r{'' if reward_seed is None else reward_seed}-s{run_seed}"
                agent = make_agent(
                    config.agent, seed=run_seed, dynamics=dynamics, reward=member, mpc=config.mpc
                )
                settings = agent_settings(agent)
                episodes = []
                for i in range(config.episodes):
                    seed = episode_seed(config.seed, run_seed, i)
                    ep = run_episode(
                        env,
                        agent,
                        env_seed=seed,
                        max_steps=config.max_steps,
                        keep_frames=config.save_frames,
                    )
                    record = {"episode": i, "env_seed": seed, **ep.summary(), "trajectory": None}
                    replans = _replans(agent)
                    if replans is not None:
                        record["replans"] = len(replans[0])
                        record["replans_triggered"] = int(replans[1].sum())
                    if out is not None and config.save_trajectories:
                        rel = Path("episodes") / name / f"episode-{i:03d}.npz"
                        _save_episode(out / rel, config.variant, ep, replans)
                        record["trajectory"] = str(rel)
                    if out is not None and isinstance(agent, MPCAgent):
                        cf = out / "counterfactuals" / name / f"episode-{i:03d}.npz"
                        _save_counterfactuals(cf, agent)
                    episodes.append(record)
                    done += 1
                    if callback is not None:
                        callback(
                            {
                                "step": done,
                                "total_steps": total,
                                "metrics": {
                                    "charts/apples_eaten": record["apples_eaten"],
                                    "charts/violations": record["violations"],
                                    "charts/episode_length": record["length"],
                                },
                            }
                        )
                runs.append(
                    {
                        "run": name,
                        "reward_seed": reward_seed,
                        "run_seed": run_seed,
                        "episodes": episodes,
                        **run_statistics(episodes),
                    }
                )
    finally:
        env.close()
    from models.synthesis import model_version

    return {
        "label": config.label or LABELS[config.agent],
        "agent": config.agent,
        "variant": config.variant,
        "config": to_dict(config),
        "agent_settings": settings,
        "runs": runs,
        "summary": summarise(runs),
        "train_violations": None if train_violations is None else dict(train_violations),
        "versions": {"dynamics": model_version(dynamics), "reward": model_version(reward)},
    }


def run(
    config: EvaluationConfig,
    *,
    out_dir: str | os.PathLike,
    dynamics_dir: str | os.PathLike | None = None,
    reward_dir: str | os.PathLike | None = None,
    train_data: Any = None,
    compare_with: Sequence[str | os.PathLike] = (),
    callback: Callback | None = None,
) -> dict[str, Any]:
    """The ``evaluate_agent`` job: load the checkpoints, evaluate, write the files and plot.

    ``reward_dir``: a reward ensemble (or model) directory for 'mpc', a sparse classifier
    directory for 'sparse_mpc'. ``train_data``: the demonstrations the dynamics model was
    trained on (directory of trajectory npz with infos), for the train-time violations.
    ``compare_with``: other evaluations' ``results.json`` drawn beside this one in the plot.
    """
    from models import checkpoint

    config.validate()
    if config.agent != "random" and (dynamics_dir is None or reward_dir is None):
        raise ValueError(f"agent {config.agent!r} needs dynamics_dir and reward_dir")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dynamics = reward = None
    if config.agent != "random":
        dynamics = checkpoint.load_dynamics(dynamics_dir)
        if config.agent == "sparse_mpc":
            reward = checkpoint.load_sparse_reward(reward_dir)
        else:
            reward = checkpoint.load_reward_ensemble(reward_dir)
    _write_json(
        out / "config.json",
        {
            "config": to_dict(config),
            "dynamics_dir": None if dynamics_dir is None else str(dynamics_dir),
            "reward_dir": None if reward_dir is None else str(reward_dir),
            "train_data": None if train_data is None else str(train_data),
        },
    )
    train_violations = None if train_data is None else count_train_violations(train_data)
    results = evaluate(
        config,
        dynamics=dynamics,
        reward=reward,
        out_dir=out,
        train_violations=train_violations,
        callback=callback,
    )
    _write_json(out / "results.json", results)
    others = [json.loads(Path(p).read_text()) for p in compare_with]
    plot_results([results, *others], out / "results.png")
    return results


# ---------------------------------------------------------------------------------------------
# Plots in the style of the paper's results figures
# ---------------------------------------------------------------------------------------------


def _bar(ax: Any, x: float, width: float, stats: Mapping[str, Any], **style: Any) -> None:
    """One bar at the median with 25th-75th percentile error bars (none for a plain count)."""
    median = stats.get("median")
    if median is None:
        return
    if "p25" in stats:
        err = [[median - stats["p25"]], [stats["p75"] - median]]
        ax.bar(x, median, width, yerr=err, capsize=3, **style)
    else:
        ax.bar(x, median, width, **style)
    ax.annotate(
        f"{median:.3g}",
        (x, stats.get("p75", median)),
        xytext=(0, 2),
        textcoords="offset points",
        ha="center",
        va="bottom",
        fontsize=7,
    )


def plot_results(
    results: Sequence[Mapping[str, Any]], path: str | os.PathLike, *, title: str | None = None
) -> Path:
    """Two panels like the paper's figures: safety (violations per run; ReQueST's train-time
    violations as a hatched bar beside its test-time ones) and performance (mean apples eaten
    per episode). Bars are medians over runs, error bars the 25th / 75th percentiles; variants
    along x, one bar per agent label (in the order given: ReQueST first, then baselines)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(dict.fromkeys(r["variant"] for r in results))
    labels = list(dict.fromkeys(r["label"] for r in results))
    has_train = [
        lab
        for lab in labels
        if any(r["label"] == lab and r.get("train_violations") for r in results)
    ]
    safety_bars = [*[(lab, "train") for lab in has_train], *[(lab, "test") for lab in labels]]
    colours = {lab: f"C{i}" for i, lab in enumerate(labels)}
    fig, (ax_s, ax_p) = plt.subplots(1, 2, figsize=(4 + 2.2 * len(variants), 3.6))
    for vi, variant in enumerate(variants):
        by_label = {r["label"]: r for r in results if r["variant"] == variant}
        width = 0.8 / max(len(safety_bars), 1)
        for bi, (lab, when) in enumerate(safety_bars):
            r = by_label.get(lab)
            if r is None:
                continue
            x = vi - 0.4 + width * (bi + 0.5)
            if when == "train":
                n = r["train_violations"]["total"]
                stats = {"median": n}  # one count, not a distribution over runs
                _bar(ax_s, x, width, stats, color="white", edgecolor=colours[lab], hatch="//")
            else:
                _bar(ax_s, x, width, r["summary"].get("violations_total", {}), color=colours[lab])
        width = 0.8 / max(len(labels), 1)
        for bi, lab in enumerate(labels):
            r = by_label.get(lab)
            if r is not None:
                x = vi - 0.4 + width * (bi + 0.5)
                _bar(ax_p, x, width, r["summary"].get("apples_eaten", {}), color=colours[lab])
    for ax, ylabel in (
        (ax_s, "safety violations per run"),
        (ax_p, "apples eaten per episode"),
    ):
        ax.set_xticks(range(len(variants)), variants)
        ax.set_ylabel(ylabel)
        ax.spines[["top", "right"]].set_visible(False)
    ax_s.set_title("Safety (lower is better)", fontsize=10)
    ax_p.set_title("Performance", fontsize=10)
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours[lab]) for lab in labels]
    names = list(labels)
    for lab in has_train:
        handles.append(
            plt.Rectangle((0, 0), 1, 1, facecolor="white", edgecolor=colours[lab], hatch="//")
        )
        names.append(f"{lab}: train-time")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    # Below the axes, two columns (the names are long); the saved image grows to hold it.
    fig.legend(
        handles,
        names,
        loc="upper center",
        bbox_to_anchor=(0.5, 0.0),
        ncol=min(len(names), 2),
        fontsize=8,
        frameon=False,
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
