"""Ground-truth masks of the first-person view match what the arena placed."""

from __future__ import annotations

import math

import numpy as np
import pytest

import sim
from sim.props import APPLE_GREEN
from sim.replay import replay
from sim.segmentation import (
    CLASS_ID,
    CLASSES,
    SegmentationRenderer,
    geom_classes,
    segment_trajectory,
)


@pytest.mark.parametrize("name", sim.VARIANTS)
def test_every_geom_of_every_variant_has_a_class(name: str, make_env) -> None:
    model = make_env(name, render_observations=False).unwrapped.model
    classes = geom_classes(model)
    assert classes.shape == (model.ngeom,)
    assert CLASS_ID["none"] not in classes
    seen = {CLASSES[c] for c in classes}
    hazard = "wall" if name.startswith("blocks") else "edge"
    common = {"sky", "floor", "gate_house", "gate", "switch", "apple", "timer", "agent"}
    assert seen == common | {hazard} | ({"block"} if name.startswith("blocks") else set())


@pytest.mark.parametrize("name", ["cliff-small", "blocks-small"])
def test_a_full_turn_sees_the_arena_and_leaves_no_pixel_unclassified(name: str, make_env) -> None:
    env = make_env(name)
    env.reset(seed=1)  # a spawn by a timer column: nothing hides the apples
    seen: set[str] = set()
    for _ in range(160):  # 2.5 rad/s at 60 Hz: 160 steps is a little over one turn
        env.step([0.0, 1.0])
        seg = env.unwrapped.render_segmentation()
        assert seg.classes.shape == seg.instances.shape == (72, 96)
        assert (seg.instances >= 0).all()  # the sky walls close the view all round
        seen |= seg.class_names()
    expected = {"sky", "floor", "timer", "apple", "gate_house", "switch"}
    expected |= {"wall", "block"} if name.startswith("blocks") else {"edge"}
    assert expected <= seen
    assert "agent" not in seen and "none" not in seen


def _face(env, xy) -> None:
    for _ in range(300):
        info = env.unwrapped._info(unsafe=False, terms={})
        x, y = info["agent_xy"]
        error = math.atan2(xy[1] - y, xy[0] - x) - info["agent_yaw"]
        error = (error + math.pi) % (2 * math.pi) - math.pi
        if abs(error) < 0.01:
            return
        env.step([0.0, float(np.clip(error * 8, -1, 1))])
    raise AssertionError(f"could not face {xy}")


@pytest.mark.parametrize(
    ("name", "seed"),
    [("cliff-small", 0), ("blocks-small", 1), ("cliff-medium", 1), ("blocks-large", 3)],
)
def test_an_apple_in_front_is_at_the_image_centre_and_vanishes_when_eaten(
    name: str, seed: int, make_env
) -> None:
    env = make_env(name)
    env.reset(seed=seed)
    task = env.unwrapped.task
    hits = 0
    for apple in task.open_apples:
        _face(env, apple.xy())
        frame = env.unwrapped._observe()
        seg = env.unwrapped.render_segmentation()
        if env.unwrapped.task.nearest_visible_apple() is None:
            continue  # behind a block or the gate house from here
        mine = seg.instances == apple.geom_id
        assert mine.any() and (seg.classes[mine] == CLASS_ID["apple"]).all()
        cols = np.nonzero(mine)[1]
        assert abs(cols.mean() - 47.5) < 3, cols.mean()
        # The RGB pixels there are the apple's green, whatever the shading.
        rgb = frame[mine].astype(np.float64)
        ref = np.array(APPLE_GREEN[:3])
        cos = rgb @ ref / (np.linalg.norm(rgb, axis=1) * np.linalg.norm(ref))
        assert np.median(cos) > 0.995 and cos.min() > 0.95
        apple.eat()
        after = env.unwrapped.render_segmentation()
        assert not (after.instances == apple.geom_id).any()
        hits += 1
    assert hits >= 1


def test_the_open_gate_is_not_drawn(make_env) -> None:
    env = make_env("blocks-small")
    env.reset(seed=0)  # this spawn sees the gate
    gate = env.unwrapped.task.gate
    assert gate.geom_id in env.unwrapped.render_segmentation().visible()
    gate.open()
    assert gate.geom_id not in env.unwrapped.render_segmentation().visible()


def test_segmentation_leaves_the_rgb_frames_alone(make_env) -> None:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (40, 2)).astype(np.float32)
    expected = replay("blocks-small", 5, actions).frames
    for share in (False, True):
        env = make_env("blocks-small", share_gl_context=share)
        frames = [env.reset(seed=5)[0]]
        env.unwrapped.render_segmentation()
        for a in actions:
            frames.append(env.step(a)[0])
            env.unwrapped.render_segmentation()
        assert np.array_equal(np.stack(frames), expected)


def test_segment_trajectory_replays_the_frames_and_masks_each_one(make_env) -> None:
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, (30, 2)).astype(np.float32)
    run = segment_trajectory("cliff-small", 7, actions)
    assert np.array_equal(run.frames, replay("cliff-small", 7, actions).frames)
    assert run.segmentation.classes.shape == (31, 72, 96)
    env = make_env("cliff-small")
    env.reset(seed=7)
    for a in actions[:10]:
        env.step(a)
    assert np.array_equal(env.unwrapped.render_segmentation().classes, run.segmentation.classes[10])
    masks_only = segment_trajectory("cliff-small", 7, actions, frames=False)
    assert np.array_equal(masks_only.segmentation.instances, run.segmentation.instances)


def test_a_segmentation_renderer_can_be_closed_twice(make_env) -> None:
    env = make_env("cliff-small", render_observations=False)
    env.reset(seed=0)
    r = SegmentationRenderer(env.unwrapped.model)
    assert r.render(env.unwrapped.data).classes.max() > 0
    r.close()
    r.close()
