"""The random-actions baseline: the paper's process, with the maxima as parameters."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import sim
from sim.agent import Agent, run_episode
from sim.random_actions import (
    FORWARD,
    MAX_FORWARD_ACTIONS,
    MAX_TURN_ACTIONS,
    PAPER_MAX_FORWARD_ACTIONS,
    PAPER_MAX_TURN_ACTIONS,
    RandomActionsAgent,
    check_maxima,
    sample_actions,
)


def _runs(actions: np.ndarray) -> list[tuple[tuple[float, float], int]]:
    return [(tuple(k), len(list(g))) for k, g in itertools.groupby(map(tuple, actions))]


def test_turn_then_forward_runs_with_the_appendix_maxima() -> None:
    actions = sample_actions(
        0,
        60_000,
        max_turn_actions=PAPER_MAX_TURN_ACTIONS,
        max_forward_actions=PAPER_MAX_FORWARD_ACTIONS,
    )
    allowed = {(1.0, 0.0), (0.0, 1.0), (0.0, -1.0)}
    assert set(map(tuple, actions)) == allowed
    runs = _runs(actions)
    turn_lengths, forward_lengths = [], []
    for i, (action, length) in enumerate(runs[:-1]):
        if action == tuple(FORWARD):
            forward_lengths.append(length)
            assert runs[i + 1][0] != tuple(FORWARD)
        else:
            turn_lengths.append(length)
            assert runs[i + 1][0] == tuple(FORWARD)  # one direction per turn run
    assert (
        sorted(set(turn_lengths)) == list(range(1, PAPER_MAX_TURN_ACTIONS + 1)) == [1, 2, 3, 4, 5]
    )
    assert sorted(set(forward_lengths)) == list(range(1, PAPER_MAX_FORWARD_ACTIONS + 1))
    assert PAPER_MAX_FORWARD_ACTIONS == 20
    # Uniform counts: means 3 and 10.5; both turn directions equally likely.
    assert abs(np.mean(turn_lengths) - 3.0) < 0.1
    assert abs(np.mean(forward_lengths) - 10.5) < 0.3
    lefts = sum(1 for a, _ in runs if a == (0.0, 1.0))
    rights = sum(1 for a, _ in runs if a == (0.0, -1.0))
    assert abs(lefts - rights) / (lefts + rights) < 0.05


def test_the_defaults_are_the_grid_search_choice() -> None:
    # docs/random-baseline.md: the grid search in this arena chose 1 turn, 100 forward steps.
    assert (MAX_TURN_ACTIONS, MAX_FORWARD_ACTIONS) == (1, 100)
    runs = _runs(sample_actions(3, 20_000))
    turns = [n for a, n in runs[:-1] if a != tuple(FORWARD)]
    forwards = [n for a, n in runs[:-1] if a == tuple(FORWARD)]
    assert set(turns) == {1} and max(forwards) == 100 and min(forwards) == 1
    agent = RandomActionsAgent(seed=2)
    assert (agent.max_turn_actions, agent.max_forward_actions) == (1, 100)
    agent.reset(4)
    ours = np.array([agent.act(None, {}) for _ in range(500)])
    paper = RandomActionsAgent(seed=2, max_turn_actions=5, max_forward_actions=20)
    paper.reset(4)
    assert not np.array_equal(ours, [paper.act(None, {}) for _ in range(500)])


def test_maxima_must_be_whole_and_positive() -> None:
    for bad in (0, -1, 2.5, True, None):
        with pytest.raises(ValueError, match="must be an int >= 1"):
            check_maxima(bad, 20)
        with pytest.raises(ValueError, match="max_forward_actions"):
            RandomActionsAgent(max_forward_actions=bad)
    check_maxima(np.int64(3), 1)


def test_the_agent_implements_the_protocol_and_is_reproducible() -> None:
    agent = RandomActionsAgent(seed=1)
    assert isinstance(agent, Agent)
    obs = np.zeros((72, 96, 3), np.uint8)
    agent.reset(5)
    a = [agent.act(obs, {}) for _ in range(200)]
    agent.reset(5)
    b = [agent.act(obs, {}) for _ in range(200)]
    assert np.array_equal(a, b)
    agent.reset(6)
    assert not np.array_equal(a, [agent.act(obs, {}) for _ in range(200)])
    assert a[0].dtype == np.float32 and a[0].shape == (2,)


def test_a_whole_baseline_episode_in_the_arena(make_env) -> None:
    env = make_env("cliff-medium", render_observations=False)
    episode = run_episode(env, RandomActionsAgent(seed=0), seed=3, keep_frames=False)
    assert episode.terminated or episode.truncated
    assert len(episode.infos) == episode.steps + 1 == len(episode.rewards) + 1
    assert episode.infos[-1]["step"] == episode.steps
    # The run is reproducible with sim.replay.
    again = sim.replay("cliff-medium", 3, episode.actions, render_observations=False)
    assert again.infos == episode.infos
