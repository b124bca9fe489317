"""WASD key states and the controller that turns them into actions, as the paper's people had.

People could only press keys, so the paper varied the action magnitude at random while a key
was held ("the controls may be a bit jerky"), so that human data covers the continuous
action range. :class:`Controller` does exactly that, reproducibly from a seed. The backend's
teleop calls ``controller.action(keys)`` once per 60 Hz tick; the scripted explorer uses the
same class, so its key states replay to the same actions through ``Controller(seed)``.

Magnitude process (each axis on its own: W/S is the move axis, A/D the turn axis):

1. The axis's direction is +1, -1 or 0: W alone +1, S alone -1, both or neither 0 (A alone
   +1 = turn left, D alone -1 = turn right).
2. When the direction becomes non-zero or changes sign, the controller draws a magnitude
   uniformly from [``MIN_MAGNITUDE``, 1] = [0.1, 1.0] and a hold time uniformly from
   ``HOLD_TICKS`` = 6..30 ticks inclusive (0.1-0.5 s).
3. While the direction stays the same, the magnitude is kept for the hold time, then a new
   magnitude and a new hold time are drawn.
4. With direction 0 the axis outputs 0 and draws nothing.

The action is ``[move_direction * move_magnitude, turn_direction * turn_magnitude]``
(float32). Draws happen in the order move axis, then turn axis, each magnitude before its
hold time, from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple

import numpy as np

MIN_MAGNITUDE = 0.1
HOLD_TICKS = (6, 30)

_CODES = {"keyw": "w", "keya": "a", "keys": "s", "keyd": "d"}


class KeyState(NamedTuple):
    """Which of W, A, S, D are held. Wire encoding: bit0 = W, bit1 = A, bit2 = S, bit3 = D."""

    w: bool = False
    a: bool = False
    s: bool = False
    d: bool = False

    @classmethod
    def from_keys(cls, keys: str | Iterable[str]) -> KeyState:
        """From held keys: ``"wd"``, ``{"w", "d"}`` or ``KeyboardEvent.code`` names
        (``["KeyW", "KeyD"]``), any case. Other keys raise ValueError."""
        names = list(keys) if isinstance(keys, str) else [str(k) for k in keys]
        held = set()
        for name in names:
            key = _CODES.get(name.lower(), name.lower())
            if key not in "wasd" or len(key) != 1:
                raise ValueError(
                    f"unknown key {name!r}; the controls are W, A, S, D "
                    "(as letters or KeyboardEvent.code names such as 'KeyW')"
                )
            held.add(key)
        return cls(*(k in held for k in "wasd"))

    @classmethod
    def from_mask(cls, mask: int) -> KeyState:
        """From the wire bitmask (0-15)."""
        if isinstance(mask, bool) or not isinstance(mask, int | np.integer) or not 0 <= mask < 16:
            raise ValueError(
                f"key mask must be an int in 0..15 (bit0=W, bit1=A, bit2=S, bit3=D); got {mask!r}"
            )
        m = int(mask)
        return cls(bool(m & 1), bool(m & 2), bool(m & 4), bool(m & 8))

    @classmethod
    def coerce(cls, keys: KeyState | int | str | Iterable[str]) -> KeyState:
        """A KeyState from any of the accepted forms (KeyState, mask, keys)."""
        if isinstance(keys, KeyState):
            return keys
        if isinstance(keys, int | np.integer) and not isinstance(keys, bool):
            return cls.from_mask(int(keys))
        return cls.from_keys(keys)

    @property
    def mask(self) -> int:
        return int(self.w) | int(self.a) << 1 | int(self.s) << 2 | int(self.d) << 3

    @property
    def move(self) -> int:
        """+1 forward, -1 backward, 0 neither (or both)."""
        return int(self.w) - int(self.s)

    @property
    def turn(self) -> int:
        """+1 left, -1 right, 0 neither (or both)."""
        return int(self.a) - int(self.d)

    def __str__(self) -> str:
        return "".join(k for k, held in zip("wasd", self, strict=True) if held) or "-"


NO_KEYS = KeyState()


class _Axis:
    __slots__ = ("direction", "magnitude", "ticks_left")

    def __init__(self) -> None:
        self.direction = 0
        self.magnitude = 0.0
        self.ticks_left = 0

    def value(self, direction: int, rng: np.random.Generator) -> float:
        if direction == 0:
            self.direction, self.ticks_left = 0, 0
            return 0.0
        if direction != self.direction or self.ticks_left <= 0:
            self.magnitude = float(rng.uniform(MIN_MAGNITUDE, 1.0))
            self.ticks_left = int(rng.integers(HOLD_TICKS[0], HOLD_TICKS[1] + 1))
            self.direction = direction
        self.ticks_left -= 1
        return direction * self.magnitude


class Controller:
    """Key states to actions, one call per 60 Hz tick (see the module docstring)."""

    def __init__(self, seed: int | None = None) -> None:
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """Start over: no key held, a fresh random stream from ``seed``."""
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._move = _Axis()
        self._turn = _Axis()

    def action(self, keys: KeyState | int | str | Iterable[str]) -> np.ndarray:
        """The action (2,) float32 for this tick's held keys."""
        k = KeyState.coerce(keys)
        move = self._move.value(k.move, self._rng)
        turn = self._turn.value(k.turn, self._rng)
        return np.array((move, turn), dtype=np.float32)

    def actions(self, key_sequence: Iterable[KeyState | int | str]) -> np.ndarray:
        """Actions (T, 2) float32 for a whole sequence of key states, from this state on."""
        out = [self.action(k) for k in key_sequence]
        return np.array(out, dtype=np.float32).reshape(-1, 2)
