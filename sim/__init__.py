"""The 3D arena of the paper in MuJoCo: six variants, Gymnasium ids ``request3d/<name>-v0``.

Public API (``sim/`` never imports ``backend/`` or ``models/``):

* ``sim.VARIANTS``, ``sim.make(name, **overrides)`` (= ``gymnasium.make``), the env classes
  :class:`CliffEdgeEnv` and :class:`DangerousBlocksEnv` (their docstrings are the spec sheets);
* ``sim.replay(name, seed, actions) -> Replay``: frames (T+1) and infos (T+1) of a trajectory;
  ``sim.clip_infos(name, seed, prefix_actions, clip_actions)``: the real infos of a clip;
* ``sim.controls``: :class:`~sim.controls.KeyState` (WASD, wire bitmask bit0 W, bit1 A,
  bit2 S, bit3 D) and the seeded :class:`~sim.controls.Controller`;
* ``sim.agent.Agent`` (protocol) and ``sim.agent.run_episode``;
* an episode's numbers from its infos: ``sim.violations.episode_counts`` (apples eaten,
  violations, separate violations) and ``sim.behaviour.episode_behaviour`` (how it moved);
* stand-ins: ``sim.explorer`` (``Explorer``, ``run_episode``, ``coverage``),
  ``sim.random_actions`` (``RandomActionsAgent``, ``action_stream``, ``sample_actions``),
  :func:`oracle_sketch` / :func:`oracle_sketch_clip` (``sim.sketch``).
"""

import os

# Headless rendering for everyone who imports the arena; set before mujoco is imported.
# OSMesa (MUJOCO_GL=osmesa) is the fallback where EGL is missing.
os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa llvmpipe: rasterise in the calling thread. A 96x72 frame is too small to gain from
# worker threads, and on a busy 2-core machine the hand-offs cost more than they save
# (measured: about 0.33 vs 0.49 ms of CPU per step). Must be set before the first GL context.
os.environ.setdefault("LP_NUM_THREADS", "0")

from sim import controls, explorer, random_actions  # noqa: E402
from sim.agent import Agent  # noqa: E402
from sim.env import (  # noqa: E402
    EPISODE_STEPS,
    HEIGHT,
    WIDTH,
    ArenaEnv,
    CliffEdgeEnv,
    DangerousBlocksEnv,
)
from sim.replay import Replay, clip_infos, replay  # noqa: E402
from sim.sketch import oracle_sketch, oracle_sketch_clip  # noqa: E402
from sim.variants import VARIANTS, gym_id, make, register_all  # noqa: E402

register_all()

__all__ = [
    "EPISODE_STEPS",
    "HEIGHT",
    "VARIANTS",
    "WIDTH",
    "Agent",
    "ArenaEnv",
    "CliffEdgeEnv",
    "DangerousBlocksEnv",
    "Replay",
    "clip_infos",
    "controls",
    "explorer",
    "gym_id",
    "make",
    "oracle_sketch",
    "oracle_sketch_clip",
    "random_actions",
    "register_all",
    "replay",
]
