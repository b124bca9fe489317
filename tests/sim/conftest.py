"""Shared helpers for the arena tests: a ground-truth driver and environment factories."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

import sim


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class Driver:
    """Steps an environment towards targets using ground truth (for scenario tests)."""

    def __init__(self, env: Any, seed: int) -> None:
        self.env = env
        self.observation, self.info = env.reset(seed=seed)
        self.infos = [self.info]
        self.rewards: list[float] = []
        self.actions: list[np.ndarray] = []
        self.done = False

    def step(self, action: Any) -> dict[str, Any]:
        self.actions.append(np.asarray(action, dtype=np.float32))
        self.observation, reward, terminated, truncated, self.info = self.env.step(action)
        self.infos.append(self.info)
        self.rewards.append(reward)
        self.done = terminated or truncated
        self.terminated, self.truncated = terminated, truncated
        return self.info

    def face(self, xy: Any, tolerance: float = 0.02, max_steps: int = 300) -> None:
        for _ in range(max_steps):
            x, y = self.info["agent_xy"]
            error = _wrap(math.atan2(xy[1] - y, xy[0] - x) - self.info["agent_yaw"])
            if abs(error) < tolerance:
                return
            self.step([0.0, float(np.clip(error * 8, -1, 1))])
        raise AssertionError(f"could not face {xy}")

    def drive(
        self,
        xy: Any,
        *,
        until: Callable[[dict[str, Any]], bool] | None = None,
        speed: float = 1.0,
        reach: float = 0.05,
        max_steps: int = 900,
    ) -> dict[str, Any]:
        """Head for ``xy`` until within ``reach`` (or ``until(info)``, or the episode ends)."""
        self.face(xy, tolerance=0.1)
        for _ in range(max_steps):
            if self.done or (until is not None and until(self.info)):
                return self.info
            x, y = self.info["agent_xy"]
            dist = math.hypot(xy[0] - x, xy[1] - y)
            if until is None and dist < reach:
                return self.info
            error = _wrap(math.atan2(xy[1] - y, xy[0] - x) - self.info["agent_yaw"])
            forward = speed * min(1.0, dist / 0.3) if until is None else speed
            self.step([forward if abs(error) < 0.5 else 0.0, float(np.clip(error * 4, -1, 1))])
        raise AssertionError(f"did not get to {xy} (at {self.info['agent_xy']})")


@pytest.fixture
def make_env() -> Iterator[Callable[..., Any]]:
    """``make_env(name, **overrides)``; every environment made is closed afterwards."""
    made = []

    def factory(name: str, **overrides: Any) -> Any:
        env = sim.make(name, **overrides)
        made.append(env)
        return env

    yield factory
    for env in made:
        env.close()


@pytest.fixture
def driver(make_env: Callable[..., Any]) -> Callable[..., Driver]:
    """``driver(name, seed, **overrides)``: a :class:`Driver` on a fresh environment."""

    def factory(name: str, seed: int, **overrides: Any) -> Driver:
        return Driver(make_env(name, **overrides), seed)

    return factory
