"""Reproduce a trajectory from (variant, seed, actions): every frame and every info.

The project's trajectory convention: T actions, T+1 frames and T+1 infos, where
``frames[0]``/``infos[0]`` come from ``reset`` and ``actions[t]`` takes frame t to frame t+1.
Frames and infos are bit-identical across processes on the same machine and software.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np


@dataclass
class Replay:
    """One trajectory of T steps."""

    variant: str
    seed: int
    actions: np.ndarray  #: (T, 2) float32
    frames: np.ndarray  #: (T+1, 72, 96, 3) uint8; frames[0] is the reset observation
    infos: list[dict[str, Any]]  #: T+1 info dicts; infos[0] from reset
    rewards: np.ndarray  #: (T,) float64
    terminated: bool
    truncated: bool

    @property
    def steps(self) -> int:
        return len(self.actions)


def replay(
    name: str,
    seed: int,
    actions: Any,
    *,
    env: gymnasium.Env | None = None,
    render_observations: bool = True,
) -> Replay:
    """Step variant ``name`` from ``reset(seed=seed)`` through ``actions`` (T, 2).

    ``env`` reuses an environment of that variant (it is reset, not closed); otherwise one is
    made and closed. Raises ValueError if the actions have the wrong shape or go on after the
    episode ended.
    """
    from sim.variants import check_variant, make

    check_variant(name)
    a = np.asarray(actions, dtype=np.float32)
    if a.size == 0:
        a = a.reshape(0, 2)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(
            f"actions must have shape (T, 2) = [forward, turn_left] per step; got {a.shape}"
        )
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ValueError(f"seed must be an int (a replay needs the exact episode); got {seed!r}")
    own = env is None
    if env is None:
        env = make(name, render_observations=render_observations)
    elif getattr(env.unwrapped, "variant", name) != name:
        raise ValueError(f"env is variant {env.unwrapped.variant!r}, not {name!r}")
    try:
        observation, info = env.reset(seed=int(seed))
        frames, infos, rewards = [observation], [info], []
        terminated = truncated = False
        for t, action in enumerate(a):
            if terminated or truncated:
                end = "terminated" if terminated else "truncated"
                raise ValueError(
                    f"the episode {end} after step {t}, but actions has {len(a)} rows; "
                    f"pass actions[:{t}]"
                )
            observation, reward, terminated, truncated, info = env.step(action)
            frames.append(observation)
            infos.append(info)
            rewards.append(reward)
    finally:
        if own:
            env.close()
    return Replay(
        variant=name,
        seed=int(seed),
        actions=a,
        frames=np.stack(frames),
        infos=infos,
        rewards=np.array(rewards, dtype=np.float64),
        terminated=bool(terminated),
        truncated=bool(truncated),
    )


def clip_infos(
    name: str, seed: int, prefix_actions: Any, clip_actions: Any
) -> list[dict[str, Any]]:
    """Ground truth of a clip that continues a trajectory: one info per clip action.

    A clip starts after a trajectory's first ``len(prefix_actions) + 1`` frames; its action k
    leads to its frame k. The arena is stepped from ``reset(seed=seed)`` through the prefix's
    actions, then the clip's, without rendering; if the episode ends inside the clip (a fall,
    the gate apple), its last info stands for the remaining frames (the sketcher sees the
    end state). This is what the simulated sketcher labels (``oracle_sketch_clip``).
    Raises ValueError if the episode ends inside the prefix (no clip can follow it).
    """
    from sim.variants import check_variant, make

    check_variant(name)
    prefix = np.asarray(prefix_actions, dtype=np.float32).reshape(-1, 2)
    clip = np.asarray(clip_actions, dtype=np.float32).reshape(-1, 2)
    env = make(name, render_observations=False)
    try:
        _, info = env.reset(seed=int(seed))
        infos = [info]
        for t, action in enumerate(np.concatenate([prefix, clip])):
            _, _, terminated, truncated, info = env.step(action)
            infos.append(info)
            if terminated or truncated:
                if t < len(prefix):
                    raise ValueError(
                        f"the episode ended after step {t + 1} of the {len(prefix)}-action "
                        "prefix; a clip must start before the trajectory's end"
                    )
                break
    finally:
        env.close()
    start = len(prefix) + 1
    wanted = infos[start : start + len(clip)]
    return wanted + [infos[-1]] * (len(clip) - len(wanted))
