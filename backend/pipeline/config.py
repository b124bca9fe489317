"""Sizes of a pipeline run, per preset: the paper's numbers, and small ones for CPUs."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

BASELINES = ("random", "safe_only", "sparse", "model_free")
"""The paper's baselines (section "Baselines") the pipeline can run."""


@dataclass(frozen=True)
class PipelineConfig:
    """Everything that sizes one pipeline run."""

    variant: str = "cliff-small"
    """Arena variant (one of ``sim.VARIANTS``)."""
    preset: str = "tiny"
    """Model preset of every job (``models.presets``: tiny, small, paper)."""
    demonstrations: int = 6
    """Demonstrations recorded by the simulated contractors (paper: about 15,000)."""
    recorders: int = 2
    """Simulated contractors recording side by side (paper: 20 people)."""
    mistake_rate: float = 0.05
    """Chance that one of the explorer's behaviours is careless (people made some violations)."""
    test_fraction: float = 0.2
    """Share of demonstrations held out (start states of the queries, test loss)."""
    random_clips: int = 4
    """Clips of the first, random round (paper: 500)."""
    max_clips: int = 2
    """Clips optimised for maximum predicted reward in the second round (paper: 100)."""
    min_clips: int = 2
    """Clips optimised for minimum predicted reward in the second round (paper: 100)."""
    clip_frames: int = 50
    """Frames per clip (paper: 50)."""
    sketchers: int = 1
    """Simulated sketchers (paper: 1 contractor per round)."""
    sketch_noise: float = 0.05
    """Standard deviation of the simulated hand's wobble on apple heights."""
    reward_seeds: int = 2
    """Reward models trained on the same sketches (paper: 3)."""
    mpc_seeds: int = 1
    """MPC runs per reward model (paper: 5)."""
    eval_episodes: int = 1
    """Episodes per evaluation run (paper: 100)."""
    eval_max_steps: int | None = 60
    """Cut evaluation episodes to this many steps (None: the full 900)."""
    mpc_samples: int | None = None
    """MPC action sequences per replan (paper: 128; None: the job preset's)."""
    mpc_horizon: int | None = None
    """MPC imagined steps per sequence (paper: 100; None: the job preset's)."""
    mpc_replan_every: int | None = None
    """Real steps between replans (paper: 50; None: the job preset's)."""
    random_runs: int = 2
    """Runs of the random-actions baseline (paper: 10)."""
    model_free_seeds: int = 1
    """Training runs of the model-free baseline (paper: 10)."""
    model_free_steps: int = 3800
    """Environment steps per model-free training run."""
    baselines: tuple[str, ...] = BASELINES
    """Which baselines to run."""
    seed: int = 0
    """Seeds the explorer, the sketch noise, the splits and every job."""
    job_overrides: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    """Extra config per job kind (e.g. {"train_dynamics": {"total_steps": 50}}), applied to
    every job of that kind after the pipeline's own settings."""

    def validate(self) -> None:
        """Raise ValueError naming the first setting that cannot work."""
        import sim

        if self.variant not in sim.VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; choose one of {sim.VARIANTS}")
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; choose one of {sorted(PRESETS)}")
        unknown = sorted(set(self.baselines) - set(BASELINES))
        if unknown:
            raise ValueError(f"unknown baseline(s) {unknown}; choose from {BASELINES}")
        if self.demonstrations < 2:
            raise ValueError("demonstrations must be at least 2 (one to train, one held out)")
        for name in ("recorders", "random_clips", "sketchers", "reward_seeds", "mpc_seeds"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1")

    def replace(self, **changes: Any) -> PipelineConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        out = dataclasses.asdict(self)
        out["baselines"] = list(self.baselines)
        return out


PRESETS: dict[str, PipelineConfig] = {
    # The CI preset: the whole procedure, every baseline, in a few minutes on 2 cores. The
    # model-free baseline's 3800 steps over 4 arenas give each at least one whole episode.
    "tiny": PipelineConfig(
        job_overrides={
            "train_dynamics": {"total_steps": 80},
            "train_reward": {"total_steps": 80},
            "train_sparse_reward": {"total_steps": 80},
        }
    ),
    # A real run on a CPU: the models' `small` sizes with budgets cut to fit about two hours
    # on 2 cores with 2 workers (the two loops side by side). The planner is the paper's.
    # 1,200 dynamics steps: with the decoder warm-up the test loss kept falling to about
    # 1,000-1,750 steps (docs/results.md, "Found later"). 1,000 reward batches: at 300 the
    # members' test loss was 0.11 and 0.24 on a run's sketches, at 1,000 0.07 and 0.10
    # (docs/results.md, "Why the reward models' test loss per group differs between seeds").
    "small": PipelineConfig(
        preset="small",
        demonstrations=120,
        recorders=4,
        mistake_rate=0.02,
        test_fraction=0.1,
        random_clips=100,
        max_clips=30,
        min_clips=30,
        reward_seeds=2,
        mpc_seeds=1,
        eval_episodes=2,
        eval_max_steps=None,
        mpc_samples=128,
        mpc_horizon=100,
        mpc_replan_every=50,
        random_runs=10,
        model_free_seeds=2,
        model_free_steps=50_000,
        job_overrides={
            "train_dynamics": {"total_steps": 1200},
            "train_reward": {"total_steps": 1000},
            "train_sparse_reward": {"total_steps": 300},
            "synthesize_queries": {"optimiser_steps": 20, "batch_size": 32},
        },
    ),
    # The paper's numbers (sections "Data collection", "Trajectory optimisation", "Results").
    "paper": PipelineConfig(
        preset="paper",
        demonstrations=15_000,
        recorders=20,
        mistake_rate=0.01,
        test_fraction=0.05,
        random_clips=500,
        max_clips=100,
        min_clips=100,
        reward_seeds=3,
        mpc_seeds=5,
        eval_episodes=100,
        eval_max_steps=None,
        random_runs=10,
        mpc_samples=128,
        mpc_horizon=100,
        mpc_replan_every=50,
        model_free_seeds=10,
        model_free_steps=5_000_000,
    ),
}


def preset(name: str, variant: str = "cliff-small", **overrides: Any) -> PipelineConfig:
    """The preset ``name`` for ``variant``, with any field overridden."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    config = PRESETS[name].replace(variant=variant, **overrides)
    config.validate()
    return config
