"""The agent interface the evaluation harness drives, and a loop that runs one episode."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import gymnasium
import numpy as np

from sim.replay import Replay


@runtime_checkable
class Agent(Protocol):
    """Anything that acts in the arena: the MPC agent, the baselines, scripted stand-ins."""

    def reset(self, seed: int | None) -> None:
        """Start an episode; ``seed`` is the episode's seed (None: carry on the agent's own
        random stream)."""
        raise NotImplementedError("reset(self, seed: int | None) -> None")

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """The action (2,) float32 in [-1, 1] for ``observation`` (72, 96, 3) uint8 and the
        step's ``info`` (ground truth: an agent under evaluation must not use it)."""
        raise NotImplementedError(
            "act(self, observation: np.ndarray, info: dict) -> np.ndarray  # (2,) float32"
        )


def run_episode(env: gymnasium.Env, agent: Agent, *, seed: int, keep_frames: bool = True) -> Replay:
    """Run ``agent`` for one whole episode of ``env`` from ``reset(seed=seed)``.

    The agent is reset with the same seed. With ``keep_frames=False`` the returned
    :class:`Replay` holds only the first frame (saves memory in long evaluations).
    """
    observation, info = env.reset(seed=seed)
    agent.reset(seed)
    frames, infos, actions, rewards = [observation], [info], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        action = np.asarray(agent.act(observation, info), dtype=np.float32)
        observation, reward, terminated, truncated, info = env.step(action)
        actions.append(action)
        rewards.append(reward)
        infos.append(info)
        if keep_frames:
            frames.append(observation)
    return Replay(
        variant=getattr(env.unwrapped, "variant", ""),
        seed=seed,
        actions=np.array(actions, dtype=np.float32).reshape(-1, 2),
        frames=np.stack(frames),
        infos=infos,
        rewards=np.array(rewards, dtype=np.float64),
        terminated=bool(terminated),
        truncated=bool(truncated),
    )
