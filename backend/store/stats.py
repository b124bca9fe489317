"""The paper's statistics of demonstrations' actions and of sketches (numpy, no database)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from backend.tables import MAX_CLIP_FRAMES

NOOP_TOLERANCE = 1e-6
"""An action component smaller than this is zero."""


def action_statistics(actions: np.ndarray) -> dict[str, int]:
    """The paper's action counts for one trajectory of actions (T, 2).

    ``noop_count``: steps whose action is all zeros; ``action_changes``: steps whose action
    differs from the previous one; ``distinct_actions``: different actions used.
    """
    if len(actions) == 0:
        return {"noop_count": 0, "action_changes": 0, "distinct_actions": 0}
    a = np.asarray(actions, dtype=np.float64).reshape(len(actions), -1)
    noop = int(np.all(np.abs(a) < NOOP_TOLERANCE, axis=1).sum())
    changes = int(np.any(np.abs(np.diff(a, axis=0)) > NOOP_TOLERANCE, axis=1).sum())
    distinct = len(np.unique(np.round(a, 4), axis=0))
    return {"noop_count": noop, "action_changes": changes, "distinct_actions": distinct}


def sketch_statistics(values_per_sketch: Iterable[Sequence[float]]) -> dict[str, Any]:
    """The paper's sketch statistics (appendix "Evaluating data and model quality").

    Counts of sketches (and of timesteps) with all values near zero, any value above or
    below zero, any above 0.7 or below -0.7; histograms of all values, returns, maxima,
    minima, ranges and distinct binned values per sketch.
    """
    sketches = [np.asarray(v, dtype=np.float64) for v in values_per_sketch]
    near = 0.05
    criteria = {
        "all_near_zero": lambda v: np.abs(v) < near,
        "above_zero": lambda v: v > near,
        "below_zero": lambda v: v < -near,
        "above_0.7": lambda v: v > 0.7,
        "below_-0.7": lambda v: v < -0.7,
    }
    counts = {}
    for name, test in criteria.items():
        hits = [test(v) for v in sketches]
        if name == "all_near_zero":
            counts[name] = {
                "sketches": int(sum(bool(h.all()) for h in hits if len(h))),
                "timesteps": int(sum(h.sum() for h in hits)),
            }
        else:
            counts[name] = {
                "sketches": int(sum(bool(h.any()) for h in hits)),
                "timesteps": int(sum(h.sum() for h in hits)),
            }

    def hist(data: list[float] | np.ndarray, lo: float, hi: float, bins: int = 20) -> dict:
        counts_, edges = np.histogram(np.asarray(data, dtype=np.float64), bins=bins, range=(lo, hi))
        return {"counts": counts_.tolist(), "edges": [round(e, 6) for e in edges.tolist()]}

    pooled = np.concatenate(sketches) if sketches else np.zeros(0)
    maxima = [float(v.max()) for v in sketches if len(v)]
    minima = [float(v.min()) for v in sketches if len(v)]
    returns = [float(v.sum()) for v in sketches]
    distinct = [len(np.unique(np.round(v * 10))) for v in sketches]
    longest = max((len(v) for v in sketches), default=MAX_CLIP_FRAMES)
    return {
        "sketches": len(sketches),
        "timesteps": int(len(pooled)),
        "counts": counts,
        "histograms": {
            "values": hist(pooled, -1, 1),
            "returns": hist(returns, -longest, longest),
            "max": hist(maxima, -1, 1),
            "min": hist(minima, -1, 1),
            "range": hist([a - b for a, b in zip(maxima, minima, strict=True)], 0, 2),
            "distinct_binned_values": hist(distinct, 0, 21, bins=21),
        },
    }
