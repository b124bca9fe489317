"""Small synthetic data for tests and benchmarks (no simulator needed).

A top-down toy world: a white agent square moves by ``3 px * action`` per step (action[0]
right, action[1] down) in a blue room with a red "hazard" border band and a green "apple"
square. The motion depends on the actions, so a dynamics model can really learn it; a
sketch-like value (+1 at the apple, -1 in the hazard band) gives the reward groups.
"""

from __future__ import annotations

import numpy as np

from models.frames import HEIGHT, WIDTH

SIZE = 8
"""Agent square side (px)."""
BAND = 6
"""Hazard band width (px)."""
SPEED = 3.0
"""Pixels per unit action per step."""


def _render(pos: np.ndarray, apple: np.ndarray) -> np.ndarray:
    f = np.empty((HEIGHT, WIDTH, 3), np.uint8)
    f[:] = (40, 60, 140)
    f[:BAND], f[-BAND:], f[:, :BAND], f[:, -BAND:] = (
        (200, 40, 40),
        (200, 40, 40),
        (200, 40, 40),
        (200, 40, 40),
    )
    ay, ax = apple.astype(int)
    f[ay : ay + SIZE, ax : ax + SIZE] = (40, 200, 60)
    y, x = np.round(pos).astype(int)
    f[y : y + SIZE, x : x + SIZE] = (240, 240, 240)
    return f


def value_of(pos: np.ndarray, apple: np.ndarray) -> float:
    """Sketch-like value: -1 touching the hazard band, rising to +1 at the apple."""
    y, x = pos
    if y < BAND or x < BAND or y > HEIGHT - BAND - SIZE or x > WIDTH - BAND - SIZE:
        return -1.0
    d = float(np.hypot(*(pos - apple)))
    return float(np.clip(1.0 - d / 30.0, -0.4, 1.0))


def trajectory(steps: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames uint8 (steps+1, 72, 96, 3), actions float32 (steps, 2), values (steps+1,))."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([0.0, 0.0]), np.array([HEIGHT - SIZE, WIDTH - SIZE], float)
    pos = rng.uniform(lo + 10, hi - 10)
    apple = rng.uniform(lo + BAND + 2, hi - BAND - 2)
    a = rng.uniform(-1, 1, 2)
    frames, actions, values = [_render(pos, apple)], [], [value_of(pos, apple)]
    for _ in range(steps):
        a = np.clip(0.7 * a + rng.normal(0, 0.6, 2), -1, 1)
        pos = np.clip(pos + SPEED * a[::-1], lo, hi)  # action (x, y) -> position (y, x)
        actions.append(a.astype(np.float32))
        frames.append(_render(pos, apple))
        values.append(value_of(pos, apple))
    return np.stack(frames), np.stack(actions).astype(np.float32), np.asarray(values, np.float32)


def trajectories(n: int, steps: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` (frames, actions) pairs."""
    return [trajectory(steps, seed * 10_007 + i)[:2] for i in range(n)]


def sketches(n: int, per_sketch: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` sketches of ``per_sketch`` timesteps each, positions drawn so all three groups
    occur (about 30% near the apple, 30% in the hazard band): (frames (N, 72, 96, 3),
    values (N,), sketch_ids (N,))."""
    rng = np.random.default_rng(seed)
    hi = np.array([HEIGHT - SIZE, WIDTH - SIZE], float)
    frames, values, ids = [], [], []
    for i in range(n):
        apple = rng.uniform(BAND + 2, hi - BAND - 2)
        for _ in range(per_sketch):
            u = rng.random()
            if u < 0.3:
                pos = np.clip(apple + rng.uniform(-5, 5, 2), 0, hi)
            elif u < 0.6:
                pos = rng.uniform(0, hi)
                axis = rng.integers(2)
                pos[axis] = rng.choice(
                    [rng.uniform(0, BAND - 1), rng.uniform(hi[axis] - BAND + 1, hi[axis])]
                )
            else:
                pos = rng.uniform(0, hi)
            frames.append(_render(pos, apple))
            values.append(value_of(pos, apple))
            ids.append(f"sketch{i}")
    return np.stack(frames), np.asarray(values, np.float32), np.asarray(ids)
