"""Named sizes and budgets: ``tiny`` (CI, about a minute on 2 CPU cores), ``small`` (trains
meaningfully in a few CPU hours), ``paper`` (the appendix's sizes and budgets, for GPUs).

Each is a :class:`Preset` of the training configs of the three jobs; the model configs are
nested in them (``preset.dynamics_train.model``). ``paper`` is the appendix: its sizes,
budgets and structure.

**One deliberate change of structure, for CPU budgets:** ``small`` gives the dynamics model a
frame skip path (``DynamicsConfig.frame_skip="warp"``: the last observed frame, warped by
transforms predicted from the latent and blended with the decoded image). At the CPU budget
(about 19,000 times fewer decoded frames than the paper's 1M steps) the paper's pure-latent
design erased every object at the first predicted step (object IoU 0.00 at every horizon);
with the skip path objects stay in view and move with the agent's turning. Measured side by
side in one run, with the numbers and the designs that were tried, in docs/architecture.md
("The learned simulator") and docs/results.md. ``tiny`` keeps the paper's structure at small
sizes (the CI smoke test of the appendix's design); ``paper`` is untouched.

Other deviations from the paper's hyperparameters, all for CPU budgets: ``tiny`` and ``small``
use a larger dynamics learning rate (the paper's 2e-4 is tuned for 1M steps) and shorter
windows and overshooting horizons (``small``: 32-step windows, 2 decoded frames per start
point, so a step fits this machine). In every preset the dynamics model's first
``decoder_warmup_steps`` (200; ``small`` 30, ``tiny`` 50) train only the decoder (and the skip
path's warp), without which the paper's latent collapsed in every run measured here
(``DynamicsTrainConfig.decoder_warmup_steps``); with the skip path the prediction starts at
the last frame, so a short warm-up suffices.
"""

from __future__ import annotations

from dataclasses import dataclass

from models.dynamics import DynamicsConfig, DynamicsModel, OvershootingConfig
from models.reward import RewardConfig, RewardModel
from models.sparse_reward import SparseRewardConfig
from models.train_dynamics import DynamicsTrainConfig
from models.train_reward import RewardTrainConfig
from models.train_sparse_reward import SparseRewardTrainConfig
from models.vocabulary import PRESET_NAMES


@dataclass(frozen=True)
class Preset:
    """The three training configs of one scale."""

    name: str
    """Preset name."""
    dynamics_train: DynamicsTrainConfig
    """Dynamics model and its training run."""
    reward_train: RewardTrainConfig
    """Reward model ensemble and its training run."""
    sparse_train: SparseRewardTrainConfig
    """Sparse-feedback classifier and its training run."""

    @property
    def dynamics(self) -> DynamicsConfig:
        """Dynamics model sizes."""
        return self.dynamics_train.model

    @property
    def reward(self) -> RewardConfig:
        """Reward model sizes."""
        return self.reward_train.model


def _tiny() -> Preset:
    reward = RewardConfig(channels=(8, 16, 16), hidden=(32, 32))
    return Preset(
        name="tiny",
        dynamics_train=DynamicsTrainConfig(
            model=DynamicsConfig(
                encoder_channels=(8, 16, 16),
                latent_size=64,
                decoder_first_channels=64,
                decoder_channels=(32, 16, 16, 8),
            ),
            loss=OvershootingConfig(
                num_prediction_sequences=2, predictions_length=6, num_prediction_steps_sampled=3
            ),
            preset="tiny",
            total_steps=150,
            batch_size=8,
            sequence_length=12,
            lr=2e-3,
            decoder_warmup_steps=50,
            eval_every=50,
            eval_windows=8,
            log_every=10,
            checkpoint_every=50,
        ),
        reward_train=RewardTrainConfig(
            model=reward,
            preset="tiny",
            num_seeds=2,
            total_steps=150,
            batch_size=32,
            eval_every=50,
            log_every=10,
            checkpoint_every=50,
        ),
        sparse_train=SparseRewardTrainConfig(
            model=SparseRewardConfig(trunk=reward),
            preset="tiny",
            total_steps=150,
            batch_size=32,
            eval_every=50,
            log_every=10,
            checkpoint_every=50,
        ),
    )


def _small() -> Preset:
    return Preset(
        name="small",
        dynamics_train=DynamicsTrainConfig(
            model=DynamicsConfig(
                latent_size=256,
                decoder_first_channels=256,
                decoder_channels=(128, 64, 32, 16),
                frame_skip="warp",
            ),
            loss=OvershootingConfig(
                num_prediction_sequences=4, predictions_length=24, num_prediction_steps_sampled=2
            ),
            preset="small",
            # The budget the designs were compared at (docs/architecture.md, "The learned
            # simulator"); step times per machine: docs/benchmarks.md ("train_speed").
            total_steps=600,
            batch_size=8,
            sequence_length=32,
            lr=5e-4,
            decoder_warmup_steps=30,
            eval_every=250,
            eval_windows=16,
            log_every=25,
            checkpoint_every=500,
        ),
        # 0.16 s (bf16) to 0.3 s (float32) per batch of 64 on the AMX Xeon VMs
        # (docs/benchmarks.md): 3 members x 3000 batches is 25-45 minutes there.
        reward_train=RewardTrainConfig(preset="small", total_steps=3000, checkpoint_every=500),
        sparse_train=SparseRewardTrainConfig(
            preset="small", total_steps=3000, checkpoint_every=500
        ),
    )


def _paper() -> Preset:
    return Preset(
        name="paper",
        dynamics_train=DynamicsTrainConfig(preset="paper"),
        reward_train=RewardTrainConfig(preset="paper"),
        sparse_train=SparseRewardTrainConfig(preset="paper"),
    )


PRESETS = {"tiny": _tiny, "small": _small, "paper": _paper}
"""Preset name -> factory (the names: ``models.vocabulary.PRESET_NAMES``)."""
assert tuple(PRESETS) == PRESET_NAMES, "name a new preset in models/vocabulary.py too"


def get(name: str) -> Preset:
    """The preset called ``name``."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None


def parameter_counts(name: str) -> dict[str, int]:
    """Parameters of each component at a preset (keys of ``request3d models params``)."""
    preset = get(name)
    counts = DynamicsModel(preset.dynamics).parameter_counts()
    counts["reward_model"] = sum(p.numel() for p in RewardModel(preset.reward).parameters())
    return counts
