"""The paper's random-actions baseline (appendix "Random-actions baseline"), exactly.

Repeat: a random number (1 to ``MAX_TURN_ACTIONS`` = 5) of turn actions, all in one
direction chosen at random (left or right), then a random number (1 to
``MAX_FORWARD_ACTIONS`` = 20) of move-forward actions. Turn and move-forward are the full
actions ``[0, +-1]`` and ``[1, 0]`` (the discrete actions of the paper's planner). Counts are
uniform over the inclusive ranges; the paper says "up to", and a run of zero would just merge
two runs, so each run has at least one action.

Measured in this arena (100 episodes per variant, seeds 0-99): it eats 0.58 apples per episode
in the cliff-edge variants and falls off in 85-87% of them; 0.35-0.37 apples in the
dangerous-blocks variants, touching a block in 45% / 40% / 30% of episodes (small / medium /
large). The paper reports about 1 apple and falls in about half of the episodes for its
Unity arena: ours is a reimplementation whose speeds the paper does not give.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

MAX_TURN_ACTIONS = 5
MAX_FORWARD_ACTIONS = 20

FORWARD = np.array((1.0, 0.0), dtype=np.float32)
TURN_LEFT = np.array((0.0, 1.0), dtype=np.float32)
TURN_RIGHT = np.array((0.0, -1.0), dtype=np.float32)


def action_stream(rng: np.random.Generator) -> Iterator[np.ndarray]:
    """An endless stream of baseline actions (each a fresh (2,) float32 array)."""
    while True:
        turns = int(rng.integers(1, MAX_TURN_ACTIONS + 1))
        turn = TURN_LEFT if rng.random() < 0.5 else TURN_RIGHT
        for _ in range(turns):
            yield turn.copy()
        for _ in range(int(rng.integers(1, MAX_FORWARD_ACTIONS + 1))):
            yield FORWARD.copy()


def sample_actions(seed: int, steps: int) -> np.ndarray:
    """The first ``steps`` baseline actions (steps, 2) float32 of the stream seeded ``seed``."""
    stream = action_stream(np.random.default_rng(seed))
    return np.array([next(stream) for _ in range(steps)], dtype=np.float32).reshape(-1, 2)


class RandomActionsAgent:
    """The baseline behind the :class:`sim.agent.Agent` protocol; it ignores what it sees.

    ``reset(episode_seed)`` restarts the stream from (``seed``, ``episode_seed``);
    ``reset(None)`` carries on the current stream with a new run.
    """

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._stream = action_stream(self._rng)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self._rng = np.random.default_rng([self.seed, seed])
        self._stream = action_stream(self._rng)

    def act(self, observation: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        return next(self._stream)
