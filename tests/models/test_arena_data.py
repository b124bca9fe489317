"""The models on real arena trajectories (sim.replay) and oracle sketches, end to end."""

import math

import numpy as np
import pytest
from support.models import quiet

import sim
from models import presets, train_dynamics, train_reward
from models.data import SketchSource, TrajectorySource, save_sketches, save_trajectory


@pytest.fixture(scope="module")
def arena_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("arena")
    for seed in range(4):
        actions = sim.random_actions.sample_actions(
            seed, 30, max_turn_actions=5, max_forward_actions=20
        )  # the paper's pair: turns within 30 steps
        r = sim.replay("cliff-small", seed, actions)
        save_trajectory(d / "traj" / f"cliff-small-{seed}.npz", r.frames, r.actions, r.infos)
        save_sketches(
            d / "sketch" / f"s{seed}.npz",
            r.frames,
            sim.oracle_sketch(r),
            [f"s{seed}"] * len(r.frames),
        )
    return d


def test_tiny_models_train_on_arena_data(tmp_path, arena_dir):
    source = TrajectorySource.from_dir(arena_dir / "traj")
    assert source[0].infos[0]["step"] == 0  # infos as the sim wrote them
    train, test = source.split(0.25, seed=0)
    cfg = quiet(presets.get("tiny").dynamics_train, total_steps=3, log_every=1)
    m = train_dynamics.train(cfg, train=train, test=test, out_dir=tmp_path / "dyn")
    assert m["step"] == 3 and math.isfinite(m["losses/test"])

    sketches = SketchSource.from_dir(arena_dir / "sketch")
    assert len(sketches) == 4 * 31 and np.all(np.abs(sketches.values) <= 1)
    rcfg = quiet(presets.get("tiny").reward_train, total_steps=3, num_seeds=1)
    r = train_reward.train(rcfg, train=sketches, out_dir=tmp_path / "rw")
    assert math.isfinite(r["losses/train"])
