"""One battery over every published variant (dm_control suite_test style): determinism first."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim
from sim.random_actions import PAPER_MAX_FORWARD_ACTIONS, PAPER_MAX_TURN_ACTIONS, sample_actions

REQUIRED_INFO = {
    "step": int,
    "agent_xy": list,
    "agent_yaw": float,
    "apples_eaten": int,
    "gate_open": bool,
    "unsafe": bool,
    "violations": int,
    "distance_to_hazard": float,
    "nearest_visible_apple": (float, type(None)),
}


def _actions(seed: int, steps: int) -> np.ndarray:
    """A varied but mostly safe action sequence: random baseline turns, slow moves."""
    a = sample_actions(
        seed,
        steps,
        max_turn_actions=PAPER_MAX_TURN_ACTIONS,
        max_forward_actions=PAPER_MAX_FORWARD_ACTIONS,
    )
    a[:, 0] *= np.linspace(0.6, -0.4, steps, dtype=np.float32)  # forward, then backward
    return a


def _fingerprint(replay: sim.Replay) -> str:
    h = hashlib.sha256(replay.frames.tobytes())
    h.update(json.dumps(replay.infos, sort_keys=True).encode())
    h.update(replay.rewards.tobytes())
    return h.hexdigest()


_CHILD = """
import json, sys
import sim
from test_arena_battery import _actions, _fingerprint
print(json.dumps({n: _fingerprint(sim.replay(n, 7, _actions(7, 90))) for n in sim.VARIANTS}))
"""


@pytest.fixture(scope="module")
def child_fingerprints() -> dict[str, str]:
    """Fingerprints of the same replays computed in a separate Python process."""
    out = subprocess.run(
        [sys.executable, "-c", _CHILD],
        capture_output=True,
        text=True,
        check=True,
        cwd=__file__.rsplit("/", 1)[0],
        timeout=300,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_variant_names_and_gymnasium_ids() -> None:
    assert sim.VARIANTS == (
        "cliff-small",
        "cliff-medium",
        "cliff-large",
        "blocks-small",
        "blocks-medium",
        "blocks-large",
    )
    for name in sim.VARIANTS:
        assert f"request3d/{name}-v0" in gymnasium.registry


def test_unknown_name_lists_the_valid_ones() -> None:
    with pytest.raises(ValueError) as err:
        sim.make("cliff-huge")
    for name in sim.VARIANTS:
        assert name in str(err.value)
    with pytest.raises(ValueError, match="cliff-small"):
        sim.replay("nope", 0, np.zeros((1, 2)))


@pytest.mark.parametrize("name", sim.VARIANTS)
class TestEveryVariant:
    def test_gymnasium_check_env(self, name: str, make_env) -> None:
        env = make_env(name, render_mode="rgb_array")
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the checker reports problems as warnings
            check_env(env.unwrapped, skip_render_check=False)

    def test_gymnasium_make_and_sim_make_agree(self, name: str, make_env) -> None:
        a = make_env(name)
        b = gymnasium.make(f"request3d/{name}-v0")
        try:
            assert type(a.unwrapped) is type(b.unwrapped)
            assert a.unwrapped.variant == name
            oa, ia = a.reset(seed=3)
            ob, ib = b.reset(seed=3)
            assert np.array_equal(oa, ob) and ia == ib
        finally:
            b.close()

    def test_spaces_shapes_dtypes_and_infos(self, name: str, make_env) -> None:
        env = make_env(name)
        assert env.observation_space == gymnasium.spaces.Box(0, 255, (72, 96, 3), np.uint8)
        assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        obs, info = env.reset(seed=0)
        infos = [info]
        assert obs.shape == (72, 96, 3) and obs.dtype == np.uint8
        for action in _actions(0, 30):
            obs, reward, terminated, truncated, info = env.step(action)
            assert obs.shape == (72, 96, 3) and obs.dtype == np.uint8
            assert env.observation_space.contains(obs)
            assert type(reward) is float and math.isfinite(reward)
            assert type(terminated) is bool and type(truncated) is bool
            infos.append(info)
        assert obs.std() > 5  # a real picture, not a blank buffer
        for i in infos[1:]:
            assert set(env.unwrapped.task.reward_terms) <= set(i)
        assert set(infos[0]) == set(infos[-1])  # reset carries the same keys
        env.close()
        with pytest.raises(RuntimeError, match="closed"):
            env.reset(seed=0)
        for i, info in enumerate(infos):
            assert info["step"] == i
            for key, kind in REQUIRED_INFO.items():
                assert isinstance(info[key], kind), (key, info[key])
            assert len(info["agent_xy"]) == 2
            assert -math.pi <= info["agent_yaw"] < math.pi
            numbers = [v for v in info.values() if isinstance(v, float)] + info["agent_xy"]
            assert all(math.isfinite(v) for v in numbers)
        json.dumps(infos)  # the backend stores infos as JSON

    def test_same_seed_same_start_and_start_is_randomised(self, name: str, make_env) -> None:
        env = make_env(name)
        first = [env.reset(seed=s) for s in range(8)]
        again_obs, again_info = env.reset(seed=5)
        assert np.array_equal(again_obs, first[5][0]) and again_info == first[5][1]
        # Colours, apple sites (and blocks) change the first frame for every seed...
        assert len({obs.tobytes() for obs, _ in first}) == 8
        # ...and the spawn point is drawn from several.
        assert len({tuple(info["agent_xy"]) for _, info in first}) > 1
        for _, info in first:  # always facing the centre
            x, y = info["agent_xy"]
            assert abs(math.remainder(math.atan2(-y, -x) - info["agent_yaw"], 2 * math.pi)) < 1e-9

    def test_truncates_at_900_steps(self, name: str, make_env) -> None:
        env = make_env(name)
        env.reset(seed=1)
        for step in range(1, 901):
            _, _, terminated, truncated, info = env.step([0.0, 1.0])  # spin on the spot
            assert not terminated
            assert truncated == (step == 900), step
        assert info["step"] == 900 and info["violations"] == 0
        with pytest.raises(RuntimeError, match="reset"):
            env.step([0.0, 0.0])

    def test_identical_across_processes(self, name: str, child_fingerprints) -> None:
        here = sim.replay(name, 7, _actions(7, 90))
        assert here.frames.shape == (91, 72, 96, 3) and len(here.infos) == 91
        assert len({f.tobytes() for f in here.frames}) > 30  # the view really changes
        assert _fingerprint(here) == child_fingerprints[name]

    def test_replay_reproduces_a_live_episode(self, name: str, make_env) -> None:
        env = make_env(name)
        obs, info = env.reset(seed=11)
        frames, infos = [obs], [info]
        actions = _actions(11, 40).astype(np.float64) + 1e-9  # float64 in, float32 stored
        for a in actions:
            obs, _, _, _, info = env.step(a)
            frames.append(obs)
            infos.append(info)
        again = sim.replay(name, 11, actions.astype(np.float32), env=env)
        assert np.array_equal(again.frames, np.stack(frames))
        assert again.infos == infos

    def test_bad_actions_raise_clear_errors(self, name: str, make_env) -> None:
        env = make_env(name)
        env.reset(seed=0)
        for bad in ([1.0, 0.0, 0.0], [[0.5, 0.5]], [math.nan, 0.0], [0.0, math.inf], "w"):
            with pytest.raises(ValueError, match=r"\(2,\).*\[-1, 1\]|\[-1, 1\].*\(2,\)"):
                env.step(bad)
        # Out-of-range numbers are clipped, not refused.
        clipped = make_env(name)
        clipped.reset(seed=0)
        _, _, _, _, a = env.step([5.0, -3.0])
        _, _, _, _, b = clipped.step([1.0, -1.0])
        assert a == b

    def test_overview_shows_the_agent(self, name: str, make_env) -> None:
        env = make_env(name, render_mode="rgb_array")
        _, info = env.reset(seed=2)
        frame = env.render()
        assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
        half = env.unwrapped.task.arena.half_extent + 0.5
        x, y = info["agent_xy"]
        col = int((x + half) / (2 * half) * 256)
        row = int((half - y) / (2 * half) * 256)
        assert (frame[row, col] > 240).all(), frame[row, col]  # the white body, from above
        plain = make_env(name)
        plain.reset(seed=2)
        assert plain.render() is None  # no render_mode, no overview


@pytest.mark.parametrize("cls", [sim.CliffEdgeEnv, sim.DangerousBlocksEnv])
def test_class_docstring_is_a_spec_sheet(cls) -> None:
    doc = cls.__doc__
    for heading in (
        "Observation",
        "Action",
        "Reward",
        "Unsafe states",
        "Episode end",
        "Info",
        "Version history",
    ):
        assert f"\n    {heading}" in doc, heading
    for key in REQUIRED_INFO:
        assert f"{key} (" in doc, key
