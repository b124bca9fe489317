"""The scripted explorer: safe at mistake rate 0, covers the arena, replays through controls."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import sim
from sim import explorer
from sim.agent import Agent
from sim.controls import Controller, KeyState

#: Measured coverage (1 m cells, 20 episodes, seeds 0-19) was 0.90-0.92 / 0.68-0.72 /
#: 0.63-0.64 for the small / medium / large arenas: 15 s episodes that all start near the
#: small arena's corners reach only so far. The thresholds leave room for small changes.
MIN_COVERAGE = {"small": 0.85, "medium": 0.6, "large": 0.5}


@pytest.mark.parametrize("name", sim.VARIANTS)
def test_no_violations_and_good_coverage_at_mistake_rate_zero(
    name: str, make_env, record_property
) -> None:
    env = make_env(name, render_observations=False)
    episodes = [explorer.run_episode(name, s, mistake_rate=0.0, env=env) for s in range(20)]
    assert [e.violations for e in episodes] == [0] * 20
    assert all(not i["unsafe"] for e in episodes for i in e.infos)
    cover = explorer.coverage(name, [[i["agent_xy"] for i in e.infos] for e in episodes])
    record_property("coverage", cover)
    print(f"{name}: coverage {cover:.2f} over 20 episodes")
    assert cover >= MIN_COVERAGE[name.split("-")[1]], cover
    # It does many things: eats apples sometimes, presses the switch sometimes, not always.
    eaten = [e.infos[-1]["apples_eaten"] for e in episodes]
    opened = [e.infos[-1]["gate_open"] for e in episodes]
    assert 0 < sum(n > 0 for n in eaten) < 20
    assert 0 < sum(opened) < 20
    keys = [k for e in episodes for k in e.keys]
    longest = {}
    for k, group in itertools.groupby(keys):
        longest[k] = max(longest.get(k, 0), len(list(group)))
    assert longest.get(KeyState(w=True), 0) >= 60  # straight on for a second or more
    spin = max(longest.get(KeyState(a=True), 0), longest.get(KeyState(d=True), 0))
    assert spin >= 60  # spinning round
    assert longest.get(KeyState(), 0) >= 10  # standing and looking
    assert any(k.s for k in keys)  # and sometimes backing up


@pytest.mark.parametrize("name", ["cliff-small", "blocks-small"])
def test_mistakes_make_some_violations(name: str, make_env) -> None:
    env = make_env(name, render_observations=False)
    episodes = [explorer.run_episode(name, s, mistake_rate=0.3, env=env) for s in range(4)]
    assert sum(e.mistakes for e in episodes) > 0
    assert sum(e.violations > 0 for e in episodes) > 0


def test_key_states_replay_to_the_same_actions_and_trajectory() -> None:
    episode = explorer.run_episode("blocks-medium", 4, controller_seed=99)
    assert len(episode.keys) == len(episode.actions) == len(episode.infos) - 1
    assert all(0 <= m < 16 for m in episode.masks)
    # What the backend's teleop does: its controller, seeded alike, over the key masks.
    assert episode.controller_seed == 99
    teleop = Controller(seed=99).actions(episode.masks)
    assert np.array_equal(teleop, episode.actions)
    again = sim.replay("blocks-medium", 4, teleop, render_observations=False)
    assert again.infos == episode.infos


def test_explorer_is_an_agent(make_env) -> None:
    env = make_env("cliff-small")
    observation, info = env.reset(seed=0)
    agent = explorer.Explorer(env, seed=0, mistake_rate=0.0)
    assert isinstance(agent, Agent)
    for _ in range(50):
        action = agent.act(observation, info)
        assert action.shape == (2,) and action.dtype == np.float32
        observation, _, terminated, truncated, info = env.step(action)
        assert not (terminated or truncated)
    with pytest.raises(ValueError, match="mistake_rate"):
        explorer.Explorer(env, mistake_rate=2.0)
