"""WASD key states and the random-magnitude controller."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from sim.controls import HOLD_TICKS, MIN_MAGNITUDE, NO_KEYS, Controller, KeyState


def test_wire_mask_round_trips_every_combination() -> None:
    seen = set()
    for mask in range(16):
        keys = KeyState.from_mask(mask)
        assert keys.mask == mask and KeyState.coerce(mask) == keys
        assert KeyState.from_keys(str(keys).replace("-", "")) == keys
        seen.add(keys)
    assert len(seen) == 16
    assert KeyState.from_mask(0b0001) == KeyState(w=True)
    assert KeyState.from_mask(0b0010) == KeyState(a=True)
    assert KeyState.from_mask(0b0100) == KeyState(s=True)
    assert KeyState.from_mask(0b1000) == KeyState(d=True)


def test_keys_from_letters_sets_and_keyboard_codes() -> None:
    assert KeyState.from_keys("wd") == KeyState(w=True, d=True)
    assert KeyState.from_keys({"W", "a"}) == KeyState(w=True, a=True)
    assert KeyState.from_keys(["KeyS", "KeyD"]) == KeyState(s=True, d=True)
    assert KeyState.from_keys("") == NO_KEYS
    for bad in ("wq", ["Space"], ["ww"]):
        with pytest.raises(ValueError, match="W, A, S, D"):
            KeyState.from_keys(bad)
    for bad in (16, -1, True, 2.0):
        with pytest.raises(ValueError, match="0..15"):
            KeyState.from_mask(bad)


def test_directions_of_every_combination() -> None:
    for w, a, s, d in itertools.product((False, True), repeat=4):
        k = KeyState(w, a, s, d)
        assert k.move == int(w) - int(s) and k.turn == int(a) - int(d)
        action = Controller(0).action(k)
        assert action.dtype == np.float32 and action.shape == (2,)
        assert np.sign(action[0]) == k.move and np.sign(action[1]) == k.turn


def test_magnitude_varies_while_a_key_is_held_as_documented() -> None:
    c = Controller(seed=3)
    values = np.array([c.action("w")[0] for _ in range(3000)])
    assert (values >= MIN_MAGNITUDE).all() and (values <= 1.0).all()
    assert values.min() < 0.15 and values.max() > 0.95  # covers the range
    # Piecewise constant, each piece held 6-30 ticks (the last piece may be cut short).
    change = np.flatnonzero(np.diff(values)) + 1
    runs = np.diff(np.concatenate(([0], change)))
    assert runs.min() >= HOLD_TICKS[0] and runs.max() <= HOLD_TICKS[1]
    assert len(set(runs.tolist())) > 15


def test_a_new_press_draws_a_new_magnitude_and_release_gives_zero() -> None:
    c = Controller(seed=0)
    first = c.action("w")[0]
    assert c.action("")[0] == 0.0
    again = c.action("w")[0]
    assert again != first  # fresh draw on a new press
    assert c.action("s")[0] < 0  # reversing draws too
    assert c.action("ws").tolist() == [0.0, 0.0]  # opposite keys cancel
    assert c.action("ad").tolist() == [0.0, 0.0]


def test_axes_are_independent_and_the_controller_is_reproducible() -> None:
    keys = ["w"] * 40 + ["wa"] * 40 + ["a"] * 40 + ["sd"] * 40 + [""] * 5 + ["d"] * 40
    a = Controller(seed=42).actions(keys)
    b = Controller(seed=42).actions([KeyState.from_keys(k).mask for k in keys])
    assert a.shape == (len(keys), 2) and a.dtype == np.float32
    assert np.array_equal(a, b)
    assert not np.array_equal(a, Controller(seed=43).actions(keys))
    c = Controller(seed=42)
    c.action("w")
    c.reset(42)
    assert np.array_equal(c.actions(keys), a)
    # Holding W then adding A does not redraw the W magnitude.
    assert a[39, 0] == a[40, 0]
