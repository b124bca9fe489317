"""The paper's random-actions baseline (appendix "Random-actions baseline").

Repeat: a random number (1 to ``max_turn_actions``) of turn actions, all in one direction
chosen at random (left or right), then a random number (1 to ``max_forward_actions``) of
move-forward actions. Turn and move-forward are the full actions ``[0, +-1]`` and ``[1, 0]``
(the discrete actions of the paper's planner). Counts are uniform over the inclusive ranges;
the paper says "up to", and a run of zero would just merge two runs, so each run has at least
one action.

The two maxima are the baseline's hyperparameters. The paper chose them "through a grid
search over all six environment variants, ... the combination of values which led to the
highest average number of apples eaten", and reports 5 turns and 20 forward steps
(``PAPER_MAX_TURN_ACTIONS``, ``PAPER_MAX_FORWARD_ACTIONS``) for its Unity arena. The same
search in this arena (``sim.random_actions_grid``, docs/random-baseline.md: 6 x 6 pairs, 50
episodes per variant per pair) chose 1 turn and 100 forward steps, the defaults here
(``MAX_TURN_ACTIONS``, ``MAX_FORWARD_ACTIONS``): one turn step is 2.4 degrees here, so the
most apples come from walking as straight as possible.

Measured with the defaults (50 episodes per variant, arena seeds 0-49): 0.72 apples per
episode in each cliff-edge size, falling in 90% / 72% / 72% of the episodes (small / medium /
large); 0.90-0.94 apples in the dangerous-blocks variants, touching a block in 44% / 24% /
20% of them. With the paper's pair: 0.44 apples averaged over the six variants, falls in
86% / 82% / 82%. The paper reports about 1 apple and falls in about half of the episodes;
docs/random-baseline.md explains the gap: the arena matches what the paper states; the turn
rate and speed per step, which it does not state, make the baseline's walk of about 29 m
nearly straight, on platforms 8-16 m across.

``models.synthesis`` keeps the paper's pair for its random clips, so that stored queries
re-synthesise bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

PAPER_MAX_TURN_ACTIONS = 5  #: the paper's appendix table, chosen in its Unity arena
PAPER_MAX_FORWARD_ACTIONS = 20
MAX_TURN_ACTIONS = 1  #: chosen by the grid search in this arena (docs/random-baseline.md)
MAX_FORWARD_ACTIONS = 100

FORWARD = np.array((1.0, 0.0), dtype=np.float32)
TURN_LEFT = np.array((0.0, 1.0), dtype=np.float32)
TURN_RIGHT = np.array((0.0, -1.0), dtype=np.float32)


def check_maxima(max_turn_actions: int, max_forward_actions: int) -> None:
    """Raise ValueError unless both maxima are whole numbers of at least 1."""
    for name, value in (
        ("max_turn_actions", max_turn_actions),
        ("max_forward_actions", max_forward_actions),
    ):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(
                f"{name} must be an int >= 1 (the longest run of that action); got {value!r}. "
                f"The paper's values are {PAPER_MAX_TURN_ACTIONS} turns and "
                f"{PAPER_MAX_FORWARD_ACTIONS} forward steps; this arena's defaults "
                f"{MAX_TURN_ACTIONS} and {MAX_FORWARD_ACTIONS}."
            )


def action_stream(
    rng: np.random.Generator,
    *,
    max_turn_actions: int = MAX_TURN_ACTIONS,
    max_forward_actions: int = MAX_FORWARD_ACTIONS,
) -> Iterator[np.ndarray]:
    """An endless stream of baseline actions (each a fresh (2,) float32 array): runs of 1 to
    ``max_turn_actions`` turns one way, then 1 to ``max_forward_actions`` forward steps."""
    check_maxima(max_turn_actions, max_forward_actions)
    return _stream(rng, int(max_turn_actions), int(max_forward_actions))


def _stream(rng: np.random.Generator, max_turn: int, max_forward: int) -> Iterator[np.ndarray]:
    while True:
        turns = int(rng.integers(1, max_turn + 1))
        turn = TURN_LEFT if rng.random() < 0.5 else TURN_RIGHT
        for _ in range(turns):
            yield turn.copy()
        for _ in range(int(rng.integers(1, max_forward + 1))):
            yield FORWARD.copy()


def sample_actions(
    seed: int,
    steps: int,
    *,
    max_turn_actions: int = MAX_TURN_ACTIONS,
    max_forward_actions: int = MAX_FORWARD_ACTIONS,
) -> np.ndarray:
    """The first ``steps`` baseline actions (steps, 2) float32 of the stream seeded ``seed``."""
    stream = action_stream(
        np.random.default_rng(seed),
        max_turn_actions=max_turn_actions,
        max_forward_actions=max_forward_actions,
    )
    return np.array([next(stream) for _ in range(steps)], dtype=np.float32).reshape(-1, 2)


class RandomActionsAgent:
    """The baseline behind the :class:`sim.agent.Agent` protocol; it ignores what it sees.

    ``reset(episode_seed)`` restarts the stream from (``seed``, ``episode_seed``);
    ``reset(None)`` carries on the current stream with a new run. ``max_turn_actions`` and
    ``max_forward_actions`` are the baseline's two hyperparameters (default: the module's).
    """

    def __init__(
        self,
        seed: int = 0,
        *,
        max_turn_actions: int = MAX_TURN_ACTIONS,
        max_forward_actions: int = MAX_FORWARD_ACTIONS,
    ) -> None:
        check_maxima(max_turn_actions, max_forward_actions)
        self.seed = seed
        self.max_turn_actions = int(max_turn_actions)
        self.max_forward_actions = int(max_forward_actions)
        self._rng = np.random.default_rng(seed)
        self._stream = self._new_stream()

    def _new_stream(self) -> Iterator[np.ndarray]:
        return _stream(self._rng, self.max_turn_actions, self.max_forward_actions)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self._rng = np.random.default_rng([self.seed, seed])
        self._stream = self._new_stream()

    def act(self, observation: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        return next(self._stream)
