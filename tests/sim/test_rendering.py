"""The first-person renderer: a GL context per renderer, or one per thread when shared."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import sim


def _episode_frames(envs: list, steps: int) -> list[list[np.ndarray]]:
    """Step the environments in turn (as an arena process does) and keep every frame."""
    rng = np.random.default_rng(3)
    frames: list[list[np.ndarray]] = [[env.reset(seed=i)[0]] for i, env in enumerate(envs)]
    for _ in range(steps):
        for i, env in enumerate(envs):
            frames[i].append(env.step(rng.uniform(-1, 1, 2).astype(np.float32))[0])
    return frames


def test_shared_and_own_contexts_render_the_same_frames() -> None:
    variants = ["cliff-small", "blocks-small", "cliff-small"]
    own = [sim.make(v).unwrapped for v in variants]
    shared = [sim.make(v, share_gl_context=True).unwrapped for v in variants]
    try:
        expected = _episode_frames(own, 25)
        got = _episode_frames(shared, 25)
    finally:
        for env in own + shared:
            env.close()
    for a, b in zip(expected, got, strict=True):
        assert np.array_equal(np.stack(a), np.stack(b))
    # Different arenas stepped in turn do give different pictures (the test can fail).
    assert not np.array_equal(expected[0][-1], expected[1][-1])


def test_closing_one_shared_renderer_leaves_the_others_working() -> None:
    first = sim.make("cliff-small", share_gl_context=True).unwrapped
    second = sim.make("cliff-small", share_gl_context=True).unwrapped
    try:
        first.reset(seed=1)
        second.reset(seed=1)
        first.close()
        frame = second.step(np.zeros(2, np.float32))[0]
        assert frame.shape == (72, 96, 3) and frame.std() > 1  # a picture, not a blank
        third = sim.make("cliff-small", share_gl_context=True).unwrapped  # after a close
        third.reset(seed=1)
        assert np.array_equal(third.step(np.zeros(2, np.float32))[0], frame)
        third.close()
    finally:
        second.close()


def test_a_shared_renderer_refuses_another_thread() -> None:
    env = sim.make("cliff-small", share_gl_context=True).unwrapped
    errors: list[BaseException] = []
    try:
        env.reset(seed=0)

        def step_elsewhere() -> None:
            try:
                env.step(np.zeros(2, np.float32))
            except RuntimeError as exc:
                errors.append(exc)

        worker = threading.Thread(target=step_elsewhere)
        worker.start()
        worker.join()
        assert len(errors) == 1 and "thread that created it" in str(errors[0])
        env.step(np.zeros(2, np.float32))  # still fine from its own thread
    finally:
        env.close()


@pytest.mark.parametrize("share", [False, True])
def test_close_is_idempotent(share: bool) -> None:
    env = sim.make("blocks-small", share_gl_context=share).unwrapped
    env.reset(seed=0)
    env.close()
    env.close()


def test_a_renderer_dropped_without_close_leaves_later_ones_correct() -> None:
    # Its GL objects must be freed in its own context; freed in whichever context is
    # current, they would delete a later renderer's buffers and garble its frames.
    def frames(env, steps: int) -> np.ndarray:  # noqa: ANN001
        rng = np.random.default_rng(2)
        out = [env.reset(seed=4)[0]]
        out += [env.step(rng.uniform(-1, 1, 2))[0] for _ in range(steps)]
        return np.stack(out)

    reference = sim.make("cliff-medium").unwrapped
    try:
        expected = frames(reference, 20)
    finally:
        reference.close()
    dropped = sim.make("cliff-small").unwrapped
    frames(dropped, 3)
    later = sim.make("cliff-medium").unwrapped
    del dropped  # never closed
    try:
        assert np.array_equal(frames(later, 20), expected)
    finally:
        later.close()
