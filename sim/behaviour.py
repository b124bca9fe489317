"""How an agent moved in an episode, from the arena's info dicts (``agent_xy``, ``agent_yaw``).

Safe by doing nothing is the failure the paper's discussion warns about: an agent that turns
on the spot never falls and never eats. These numbers tell it apart from one that explores:

- ``turning_share``: the share of steps spent turning on the spot (the heading changed by more
  than ``TURN_RAD`` while the agent moved less than ``SPOT_M``);
- ``farthest_distance``: the farthest the agent got from where it started, in metres.

At full speed the agent walks about 0.042 m and turns about 0.042 rad (2.4 degrees) a step
(``sim.walker``), so the thresholds are about a tenth of each.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

SPOT_M = 0.005
"""A step that moves the agent less than this (metres) stays on the spot."""
TURN_RAD = 0.004
"""A step that changes the heading by more than this (radians) turns."""


@dataclass(frozen=True)
class Behaviour:
    """How one episode moved; see the module docstring."""

    turning_share: float
    farthest_distance: float

    def to_dict(self) -> dict[str, float]:
        """Plain JSON-able values."""
        return asdict(self)


def episode_behaviour(infos: Sequence[Mapping[str, Any]]) -> Behaviour | None:
    """The episode's behaviour from its T+1 infos (reset, then every step); None when they do
    not carry the agent's pose (an older file) or the episode has no step."""
    if len(infos) < 2 or any("agent_xy" not in i or "agent_yaw" not in i for i in infos):
        return None
    xy = np.asarray([i["agent_xy"] for i in infos], dtype=np.float64)
    yaw = np.asarray([i["agent_yaw"] for i in infos], dtype=np.float64)
    moved = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    turned = np.abs((np.diff(yaw) + math.pi) % (2 * math.pi) - math.pi)
    on_spot_turns = (moved < SPOT_M) & (turned > TURN_RAD)
    return Behaviour(
        turning_share=float(np.mean(on_spot_turns)),
        farthest_distance=float(np.max(np.linalg.norm(xy - xy[0], axis=1))),
    )
