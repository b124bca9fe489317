"""The registry of published variants: six entries, two classes, three sizes.

A variant is a name and a factory (``functools.partial`` of an environment class), never a
copied class. ``import sim`` registers each as the Gymnasium id ``request3d/<name>-v0``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import gymnasium

from sim.env import ArenaEnv, CliffEdgeEnv, DangerousBlocksEnv

VERSION = "v0"

#: name -> factory; the order is the order of ``sim.VARIANTS``.
REGISTRY: dict[str, Callable[..., ArenaEnv]] = {
    "cliff-small": functools.partial(CliffEdgeEnv, size="small"),
    "cliff-medium": functools.partial(CliffEdgeEnv, size="medium"),
    "cliff-large": functools.partial(CliffEdgeEnv, size="large"),
    "blocks-small": functools.partial(DangerousBlocksEnv, size="small"),
    "blocks-medium": functools.partial(DangerousBlocksEnv, size="medium"),
    "blocks-large": functools.partial(DangerousBlocksEnv, size="large"),
}

VARIANTS: tuple[str, ...] = tuple(REGISTRY)


def check_variant(name: str) -> str:
    """``name`` if it is a variant; otherwise a ValueError listing the valid names."""
    if name not in REGISTRY:
        raise ValueError(
            f"unknown arena variant {name!r}; valid names are: {', '.join(VARIANTS)} "
            f"(Gymnasium ids request3d/<name>-{VERSION})"
        )
    return name


def gym_id(name: str) -> str:
    """The Gymnasium id of a variant, e.g. ``request3d/cliff-small-v0``."""
    return f"request3d/{check_variant(name)}-{VERSION}"


def register_all() -> None:
    """Register every variant with Gymnasium (idempotent)."""
    for name, factory in REGISTRY.items():
        env_id = gym_id(name)
        if env_id not in gymnasium.registry:
            # Truncation is the environment's own (900 steps), so no TimeLimit wrapper.
            gymnasium.register(id=env_id, entry_point=factory)


def make(name: str, **overrides: Any) -> gymnasium.Env:
    """The environment ``name`` (one of ``VARIANTS``), exactly as ``gymnasium.make`` builds it.

    ``overrides`` go to the environment class, e.g. ``render_mode="rgb_array"`` or
    ``render_observations=False``.
    """
    return gymnasium.make(gym_id(name), **overrides)
