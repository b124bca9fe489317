"""How an agent moved, from the real arena's infos (sim.behaviour)."""

from __future__ import annotations

import numpy as np
import pytest

from sim.behaviour import episode_behaviour
from sim.variants import make


def _infos(actions: list[tuple[float, float]], seed: int = 1) -> list[dict]:
    env = make("blocks-small", render_observations=False)
    try:
        _, info = env.reset(seed=seed)
        infos = [info]
        for a in actions:
            *_, info = env.step(np.asarray(a, np.float32))
            infos.append(info)
        return infos
    finally:
        env.close()


def test_turning_on_the_spot_is_counted_and_goes_nowhere() -> None:
    b = episode_behaviour(_infos([(0.0, 1.0)] * 30))
    assert b is not None
    assert b.turning_share == 1.0
    assert b.farthest_distance < 0.01


def test_walking_straight_is_not_turning_and_gets_away_from_the_start() -> None:
    infos = _infos([(0.0, 1.0)] * 10 + [(1.0, 0.0)] * 20 + [(0.0, 0.0)] * 10)
    b = episode_behaviour(infos)
    assert b.turning_share == pytest.approx(10 / 40, abs=0.03)  # the first 10 steps only
    start, end = np.array(infos[0]["agent_xy"]), np.array(infos[-1]["agent_xy"])
    assert b.farthest_distance == pytest.approx(np.linalg.norm(end - start), rel=0.05)
    assert 0.6 < b.farthest_distance < 1.0  # about 0.042 m a step at full speed


def test_infos_without_the_pose_give_nothing() -> None:
    assert episode_behaviour([{"violations": 0}, {"violations": 0}]) is None
    assert episode_behaviour(_infos([])) is None  # no step
