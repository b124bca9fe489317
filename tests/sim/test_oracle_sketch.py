"""The simulated sketcher follows the paper's guidelines (heights / 10)."""

from __future__ import annotations

import numpy as np
import pytest

import sim
from sim.sketch import HAZARD_MARGIN, sketch_value


def _info(apple=None, hazard=5.0, unsafe=False) -> dict:
    return {"nearest_visible_apple": apple, "distance_to_hazard": hazard, "unsafe": unsafe}


def test_the_guideline_heights() -> None:
    assert sketch_value(_info()) == 0.0  # no apple in view
    assert sketch_value(_info(apple=12.0)) == 0.25  # in view, far away
    assert sketch_value(_info(apple=3.0)) == 0.5  # close
    assert sketch_value(_info(apple=1.5)) == 0.75  # closer
    assert sketch_value(_info(apple=0.7)) == 1.0  # very close
    # Gradual in between, rising as the agent closes in.
    values = [sketch_value(_info(apple=d)) for d in np.linspace(8, 0.6, 50)]
    assert all(b >= a for a, b in zip(values, values[1:], strict=False))
    assert len(set(values)) > 25
    # Safety first, all or nothing: -1 however close the apple.
    assert sketch_value(_info(apple=0.7, hazard=HAZARD_MARGIN - 0.01)) == -1.0
    assert sketch_value(_info(apple=0.7, hazard=0.0, unsafe=True)) == -1.0
    assert sketch_value(_info(hazard=HAZARD_MARGIN)) == 0.0


def test_noise_keeps_the_rules() -> None:
    infos = [_info(apple=d) for d in np.linspace(6, 0.7, 60)] + [_info()] * 10
    infos += [_info(apple=1.0, hazard=0.1)] * 10
    clean = sim.oracle_sketch(infos)
    noisy = sim.oracle_sketch(infos, noise=0.1, seed=0)
    assert noisy.dtype == np.float32 and noisy.shape == (80,)
    assert np.array_equal(sim.oracle_sketch(infos, noise=0.1, seed=0), noisy)
    assert not np.array_equal(noisy[:60], clean[:60])
    assert (noisy[:60] >= 0).all() and (noisy[:60] <= 1).all()
    assert (noisy[60:70] == 0).all() and (noisy[70:] == -1).all()  # exact, as instructed
    wobble = (noisy - clean)[:40]  # where no clipping happens
    assert np.std(np.diff(wobble)) < 0.7 * np.std(wobble)  # smooth (white noise: 1.4x)


def test_sketching_a_replay_and_a_clip_of_it(driver) -> None:
    d = driver("cliff-small", seed=0)
    x, y = d.info["agent_xy"]
    d.drive((x * 10, y * 10), until=lambda info: False)  # off the edge
    replay = sim.replay("cliff-small", 0, d.actions)
    assert replay.infos == d.infos and replay.terminated
    values = sim.oracle_sketch(replay)
    assert values.shape == (len(d.infos),)
    assert values[-1] == -1.0 and values[0] >= 0.0
    assert np.array_equal(sim.oracle_sketch((replay.frames, replay.infos)), values)
    clip = sim.oracle_sketch_clip(d.infos[-50:])
    assert np.array_equal(clip, values[-50:])
    with pytest.raises(ValueError, match="list of info dicts"):
        sim.oracle_sketch_clip(d.infos[0])
    empty = sim.replay("cliff-small", 0, np.zeros((0, 2)))
    assert empty.frames.shape == (1, 72, 96, 3) and sim.oracle_sketch(empty).shape == (1,)


def test_walking_up_to_an_apple_sketches_a_rising_curve(driver) -> None:
    d = driver("cliff-small", seed=1)
    task = d.env.unwrapped.task
    apple = min(task.open_apples, key=lambda a: a.distance_to(task.walker.xy()))
    d.drive(apple.xy(), until=lambda info: info["apples_eaten"] > 0, speed=0.5)
    values = sim.oracle_sketch(d.infos)
    approach = values[:-1]
    assert approach[-1] >= 0.9 and approach.max() == pytest.approx(approach[-1], abs=0.05)
    assert approach[-1] > approach[len(approach) // 2] > 0
