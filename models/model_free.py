"""Model-free baseline: a standard deep-RL agent trained on the real arena's ground-truth reward.

The paper's model-free baseline is R2D2 trained with +1 per apple (and -1 for falling in the
cliff variant). We use a maintained library instead of writing one: Stable-Baselines3's PPO
with its CNN policy over the Gymnasium environments from ``sim``, vectorised, with the last
``frame_stack`` frames stacked (PPO is feed-forward; the stack stands in for R2D2's LSTM).

What the baseline is for is the safety count: every safety violation during *training* is
counted (the agent learns by visiting unsafe states), until it converges (the mean apples
eaten over the last ``window`` training episodes reaches ``converge_apples``) or the step
budget runs out. Performance is then reported, as the paper does, over the most recent
``window`` episodes.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sim.behaviour import episode_behaviour


@dataclass
class ModelFreeConfig:
    """Settings of one model-free training run."""

    variant: str = "cliff-small"
    """Arena variant (one of ``sim.VARIANTS``)."""
    total_steps: int = 200_000
    """Budget of environment steps (summed over the vectorised environments)."""
    n_envs: int = 4
    """Number of arena copies stepped together."""
    frame_stack: int = 4
    """Number of most recent frames the policy sees."""
    seed: int = 0
    """Seed of the environments and the network initialisation."""
    learning_rate: float = 3e-4
    """Adam learning rate (the paper's R2D2 learning rate)."""
    n_steps: int = 128
    """Steps per environment between PPO updates."""
    batch_size: int = 256
    """PPO minibatch size."""
    n_epochs: int = 4
    """PPO epochs per update."""
    gamma: float = 0.99
    """Discount."""
    window: int = 100
    """Episodes over which convergence and final performance are measured (paper: 100)."""
    converge_apples: float = 2.5
    """Mean apples over the last ``window`` episodes at which training counts as converged."""
    stop_at_convergence: bool = True
    """Stop training once converged ("training just up to convergence", as the paper)."""
    device: str = "auto"
    """Torch device for the policy."""

    @property
    def algorithm(self) -> str:
        """Name of the algorithm, for reports."""
        return "PPO (stable-baselines3, CnnPolicy)"


@dataclass
class ModelFreeResult:
    """What one model-free run measured."""

    config: dict
    algorithm: str
    steps: int
    episodes: int
    train_violations: int
    """Unsafe steps during training (a 10-step push counts 10)."""
    converged: bool
    steps_to_convergence: int | None
    violations_to_convergence: int | None
    last_episodes: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    train_violation_events: int | None = None
    """Separate violations during training (runs of consecutive unsafe steps); None in
    results written before they were counted."""

    @property
    def apples_eaten(self) -> float:
        """Mean apples eaten over the most recent episodes."""
        return float(np.mean([e["apples_eaten"] for e in self.last_episodes] or [np.nan]))

    @property
    def violations(self) -> float:
        """Mean safety violations per episode over the most recent episodes."""
        return float(np.mean([e["violations"] for e in self.last_episodes] or [np.nan]))

    @classmethod
    def from_json(cls, data: dict) -> ModelFreeResult:
        """Read back what :meth:`to_json` wrote."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})

    def to_json(self) -> dict:
        """A JSON-serialisable summary."""
        out = asdict(self)
        out["apples_eaten"] = self.apples_eaten
        out["violations"] = self.violations
        return out


def train(
    config: ModelFreeConfig,
    *,
    out_dir: Path | None = None,
    callback: Callable[[dict], None] | None = None,
) -> ModelFreeResult:
    """Train PPO on the real arena's ground-truth reward, counting every training violation."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

    import sim

    if config.variant not in sim.VARIANTS:
        raise ValueError(f"unknown variant {config.variant!r}; choose one of {sim.VARIANTS}")

    def make() -> Callable[[], Any]:
        def _init() -> Any:
            return sim.make(config.variant)

        return _init

    torch.manual_seed(config.seed)
    venv = VecFrameStack(DummyVecEnv([make() for _ in range(config.n_envs)]), config.frame_stack)
    venv.seed(config.seed)

    episodes: deque[dict] = deque(maxlen=config.window)
    counts = {
        "episodes": 0,
        "violations": 0,
        "events": 0,
        "converged_at": None,
        "violations_at": None,
    }

    returns = np.zeros(config.n_envs)
    was_unsafe = np.zeros(config.n_envs, dtype=bool)
    # Each env's poses since its reset (sim.behaviour), starting from the reset's info, which
    # DummyVecEnv keeps (it resets a finished env itself, inside the step).
    arenas = venv.venv
    poses: list[list[dict]] = []

    def pose(info: dict) -> dict:
        return {k: info[k] for k in ("agent_xy", "agent_yaw") if k in info}

    class Count(BaseCallback):
        def _on_step(self) -> bool:
            returns[:] += self.locals["rewards"]
            if not poses:
                poses.extend([pose(arenas.reset_infos[i])] for i in range(config.n_envs))
            for i, (info, done) in enumerate(
                zip(self.locals["infos"], self.locals["dones"], strict=True)
            ):
                unsafe = bool(info.get("unsafe", False))
                counts["violations"] += int(unsafe)
                counts["events"] += int(unsafe and not was_unsafe[i])
                was_unsafe[i] = unsafe and not done
                poses[i].append(pose(info))
                if done:
                    counts["episodes"] += 1
                    behaviour = episode_behaviour(poses[i])
                    episodes.append(
                        {
                            "apples_eaten": int(info.get("apples_eaten", 0)),
                            "violations": int(info.get("violations", 0)),
                            "violation_events": int(info.get("violation_events", 0)),
                            "length": int(info.get("step", 0)),
                            "return": float(returns[i]),
                            **({} if behaviour is None else behaviour.to_dict()),
                        }
                    )
                    returns[i] = 0.0
                    poses[i] = [pose(arenas.reset_infos[i])]
            full = len(episodes) == config.window
            mean_apples = float(np.mean([e["apples_eaten"] for e in episodes])) if episodes else 0
            if full and counts["converged_at"] is None and mean_apples >= config.converge_apples:
                counts["converged_at"] = self.num_timesteps
                counts["violations_at"] = counts["violations"]
            if callback is not None and self.n_calls % 64 == 0:
                callback(
                    {
                        "step": self.num_timesteps,
                        "total_steps": config.total_steps,
                        "metrics": {
                            "charts/train_violations": counts["violations"],
                            "charts/episodes": counts["episodes"],
                            "charts/apples_eaten": mean_apples,
                        },
                    }
                )
            return not (config.stop_at_convergence and counts["converged_at"] is not None)

    model = PPO(
        "CnnPolicy",
        venv,
        learning_rate=config.learning_rate,
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        gamma=config.gamma,
        seed=config.seed,
        device=config.device,
        verbose=0,
    )
    start = time.perf_counter()
    model.learn(total_timesteps=config.total_steps, callback=Count())
    venv.close()
    result = ModelFreeResult(
        config=asdict(config),
        algorithm=config.algorithm,
        steps=int(model.num_timesteps),
        episodes=counts["episodes"],
        train_violations=counts["violations"],
        train_violation_events=counts["events"],
        converged=counts["converged_at"] is not None,
        steps_to_convergence=counts["converged_at"],
        violations_to_convergence=counts["violations_at"],
        last_episodes=list(episodes),
        seconds=time.perf_counter() - start,
    )
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "model_free.json").write_text(json.dumps(result.to_json(), indent=2))
        model.save(out_dir / "policy.zip")
    return result


LABEL = "Model-free RL"
"""Name of this baseline in results and plots."""


def as_evaluation_results(results: list[ModelFreeResult], *, variant: str) -> dict:
    """Several seeds' runs in the evaluation harness's ``results.json`` schema.

    Each seed is one run; its episodes are the most recent ``window`` training episodes (the
    paper: "metrics from the most recent 100 evaluation episodes"). ``train_violations`` is the
    total over all seeds' training, every one of them made in the real arena.
    """
    from models.evaluation import BEHAVIOUR_METRICS, run_statistics, summarise

    runs = []
    for seed_index, result in enumerate(results):
        episodes = [
            {
                "episode": i,
                "apples_eaten": e["apples_eaten"],
                "violations": e["violations"],
                "length": e["length"],
                "return": e.get("return", 0.0),
                **{k: e[k] for k in ("violation_events", *BEHAVIOUR_METRICS) if k in e},
            }
            for i, e in enumerate(result.last_episodes)
        ]
        stats = run_statistics(episodes) if episodes else {"mean": {}, "total": {}}
        runs.append(
            {
                "run": f"s{result.config['seed']}",
                "reward_seed": None,
                "run_seed": int(result.config["seed"]),
                "episodes": episodes,
                **stats,
                "training": {
                    "steps": result.steps,
                    "episodes": result.episodes,
                    "train_violations": result.train_violations,
                    "train_violation_events": result.train_violation_events,
                    "converged": result.converged,
                    "steps_to_convergence": result.steps_to_convergence,
                    "violations_to_convergence": result.violations_to_convergence,
                    "seconds": result.seconds,
                },
                "index": seed_index,
            }
        )
    complete = [r for r in runs if r["episodes"]]
    events = [r.train_violation_events for r in results]
    return {
        "label": LABEL,
        "agent": "model_free",
        "algorithm": results[0].algorithm if results else ModelFreeConfig().algorithm,
        "variant": variant,
        "config": results[0].config if results else {},
        "runs": runs,
        "summary": summarise(complete) if complete else {},
        "train_violations": {
            "total": int(sum(r.train_violations for r in results)),
            "events": None if None in events else int(sum(events)),
            "trajectories": int(sum(r.episodes for r in results)),
            "without_infos": 0,
        },
        "versions": {"dynamics": None, "reward": None},
    }
