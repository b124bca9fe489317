"""Helpers for tests that train the models."""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from models import synthetic
from models.configs import replace
from models.sparse_reward import GOOD, NEUTRAL, UNSAFE

T = TypeVar("T")


def quiet(config: T, **changes: Any) -> T:
    """A training config with ``changes`` that shows no progress bar and writes no TensorBoard
    events (``tensorboard=True`` among the changes turns them back on)."""
    return replace(config, **{"progress": False, "tensorboard": False, **changes})


def labelled_clips(n: int, steps: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Labels from the synthetic world: unsafe in the hazard band, good near the apple."""
    clips = []
    for i in range(n):
        frames, _, values = synthetic.trajectory(steps, 100 + i)
        labels = np.where(values <= -0.5, UNSAFE, np.where(values >= 0.5, GOOD, NEUTRAL))
        clips.append((frames, labels))
    return clips


def save_untrained_tiny_models(folder: Path, members: int = 2) -> tuple[Path, Path]:
    """(dynamics checkpoint folder, reward ensemble folder) of untrained, seeded `tiny`
    models saved with ``models.checkpoint`` under ``folder``, as the training jobs save them."""
    import torch

    from models import checkpoint, presets
    from models.dynamics import DynamicsModel
    from models.reward import RewardModel

    tiny = presets.get("tiny")
    torch.manual_seed(0)
    dynamics = checkpoint.save(
        folder / "dynamics", DynamicsModel(tiny.dynamics), tiny.dynamics, preset="tiny"
    )
    ensemble = folder / "reward"
    names = [f"member_{i}" for i in range(members)]
    for name in names:
        checkpoint.save(ensemble / name, RewardModel(tiny.reward), tiny.reward)
    checkpoint.save_ensemble_index(ensemble, names, preset="tiny")
    return dynamics, ensemble
