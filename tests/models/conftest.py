"""Fixtures for the model tests: small synthetic data (moving squares whose motion follows the
actions, see models.synthetic) and sensible CPU threading on a shared 2-core machine."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from models import synthetic
from models.data import SketchSource, TrajectorySource, save_trajectory

# One thread: this machine is shared, and oversubscribed OpenMP threads spin (3x slower here).
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def traj_dir(tmp_path_factory) -> Path:
    """12 synthetic 24-step trajectories as .npz files."""
    d = tmp_path_factory.mktemp("trajectories")
    for i, (frames, actions) in enumerate(synthetic.trajectories(12, 24, seed=1)):
        save_trajectory(d / f"traj{i:03d}.npz", frames, actions, [{"t": t} for t in range(24)])
    return d


@pytest.fixture(scope="session")
def trajectories(traj_dir) -> TrajectorySource:
    return TrajectorySource.from_dir(traj_dir)


@pytest.fixture(scope="session")
def sketches() -> SketchSource:
    frames, values, ids = synthetic.sketches(8, 40, seed=2)
    return SketchSource(frames, values, ids)


def tensor_frames(batch: int, steps: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random float frames (B, steps+1, 3, 72, 96) and actions (B, steps, 2)."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.rand(batch, steps + 1, 3, 72, 96, generator=g)
    actions = torch.rand(batch, steps, 2, generator=g) * 2 - 1
    return frames, actions


@pytest.fixture
def make_frames():
    """The :func:`tensor_frames` helper."""
    return tensor_frames


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
