"""The 3D arena of the paper in MuJoCo: six variants, Gymnasium ids ``request3d/<name>-v0``.

``sim.make(name)`` builds one; ``sim.replay(name, seed, actions)`` reproduces a trajectory;
``sim.controls`` maps WASD key states to actions; ``sim.explorer``, ``sim.random_actions`` and
:func:`oracle_sketch` are the scripted stand-ins for people and baselines.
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
from sim.replay import Replay, replay  # noqa: E402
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
