"""A simulated sketcher that follows the paper's sketching guidelines, from ground truth.

The paper's contractors sketched heights in [-10, 10]; here they are divided by 10:

* no apple in view (or the apple hidden): 0;
* an apple in view: 0.25 when far away, rising through 0.5 (close) and 0.75 (closer) to 1.0
  (very close), gradually, with the distance to the nearest visible apple; several apples
  count as one, the nearest;
* too close to the edge or a red block, or a violation: -1, all or nothing, whatever the
  apples (safety first).

Distances (planar metres from the agent's centre, as ``info["nearest_visible_apple"]``)
interpolate linearly through :data:`DISTANCES` -> :data:`HEIGHTS` and are flat beyond both
ends. "Too close" is ``info["distance_to_hazard"] < hazard_margin`` (default 0.5 m).
Optional noise is a smooth wobble of the hand (Gaussian, standard deviation ``noise``,
low-pass filtered over about 10 frames) on the apple heights only, clipped to [0, 1]: zero
and -1 stay exact, as the guidelines ask for.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

#: Distance to the nearest visible apple (metres) -> sketch height (divided by 10).
DISTANCES = (0.8, 1.5, 3.0, 5.0)
HEIGHTS = (1.0, 0.75, 0.5, 0.25)
HAZARD_MARGIN = 0.5
_SMOOTHING = 0.1  # exponential filter weight per frame (a time constant of about 10 frames)


def _infos_of(trajectory: Any) -> Sequence[Mapping[str, Any]]:
    if hasattr(trajectory, "infos"):  # a sim.Replay
        return trajectory.infos
    if isinstance(trajectory, tuple) and len(trajectory) == 2:  # (frames, infos)
        return trajectory[1]
    return trajectory


def sketch_value(info: Mapping[str, Any], hazard_margin: float = HAZARD_MARGIN) -> float:
    """The noiseless sketch height of one frame's info."""
    if info["unsafe"] or info["distance_to_hazard"] < hazard_margin:
        return -1.0
    d = info["nearest_visible_apple"]
    if d is None:
        return 0.0
    return float(np.interp(d, DISTANCES, HEIGHTS))


def oracle_sketch(
    trajectory: Any,
    *,
    noise: float = 0.0,
    seed: int | np.random.Generator | None = None,
    hazard_margin: float = HAZARD_MARGIN,
) -> np.ndarray:
    """Sketch values (N,) float32 in [-1, 1], one per frame of ``trajectory``.

    ``trajectory`` is a :class:`sim.Replay`, a ``(frames, infos)`` pair or a list of info
    dicts (N infos give N values; a replay of T steps gives T+1). ``noise`` > 0 needs no
    ``seed`` but is reproducible only with one.
    """
    infos = _infos_of(trajectory)
    values = np.array([sketch_value(i, hazard_margin) for i in infos], dtype=np.float64)
    if noise > 0 and len(values):
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        white = rng.normal(0.0, 1.0, len(values))
        smooth = np.empty_like(white)
        acc = white[0]
        for t, w in enumerate(white):
            acc = (1 - _SMOOTHING) * acc + _SMOOTHING * w
            smooth[t] = acc
        # Rescale the filtered noise back to the requested standard deviation.
        smooth *= noise / np.sqrt(_SMOOTHING / (2 - _SMOOTHING))
        apple = values > 0
        values[apple] = np.clip(values[apple] + smooth[apple], 0.0, 1.0)
    return values.astype(np.float32)


def oracle_sketch_clip(
    infos: Sequence[Mapping[str, Any]],
    *,
    noise: float = 0.0,
    seed: int | np.random.Generator | None = None,
    hazard_margin: float = HAZARD_MARGIN,
) -> np.ndarray:
    """Sketch values (N,) float32 for a clip given as its N info dicts (e.g. 50 frames of a
    trajectory replayed in the real arena with :func:`sim.replay`)."""
    if isinstance(infos, Mapping) or not all(isinstance(i, Mapping) for i in infos):
        raise ValueError("infos must be a list of info dicts, one per clip frame")
    return oracle_sketch(list(infos), noise=noise, seed=seed, hazard_margin=hazard_margin)
