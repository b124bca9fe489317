"""The things in the arena: apples, the floor switch, the gate house, red blocks, timer columns.

Each prop writes its own MJCF (``worldbody_xml``), resolves its ids once (``bind``) and is read
and changed through named methods only. Props that move without physics (apples, the gate,
the green part of a timer column) hang on mocap bodies so that moving them is just a write
to ``data.mocap_pos``; props that are hidden (eaten apples, the open gate) move to
``HIDDEN_GROUP``, which no camera draws.
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np

from sim import layout

SCENERY_GROUP = 0  #: floor, walls, sky.
PROP_GROUP = 2  #: apples, switch, gate, blocks, timer columns.
HIDDEN_GROUP = 5  #: drawn by no camera.

APPLE_GREEN = (0.30, 0.85, 0.15, 1.0)
BLOCK_RED = (0.85, 0.08, 0.08, 1.0)
TIMER_GREEN = (0.10, 0.75, 0.25, 1.0)
TIMER_BLACK = (0.04, 0.04, 0.04, 1.0)
GATE_GREY = (0.72, 0.72, 0.78, 1.0)
SWITCH_UP = (0.98, 0.78, 0.05, 1.0)
SWITCH_DOWN = (0.35, 0.28, 0.05, 1.0)

#: Collision classes: static obstacles collide with the agent and blocks; the agent with
#: obstacles and blocks; blocks with everything. Apples, the switch and the floor collide
#: with nothing (the floor needs no contact: nothing moves vertically).
OBSTACLE = 'contype="0" conaffinity="1"'
NO_COLLISION = 'contype="0" conaffinity="0"'
BLOCK_COLLISION = 'contype="3" conaffinity="3"'


def rgba_text(c: tuple[float, ...]) -> str:
    """An RGBA tuple as MJCF writes it."""
    return " ".join(f"{v:.3f}" for v in c)


def box_gap(xy: Any, centre: Any, half: float, radius: float) -> float:
    """Planar gap between a ball (centre ``xy``, ``radius``) and an upright square box
    (``centre``, half side ``half``); 0 if they overlap."""
    dx = max(abs(xy[0] - centre[0]) - half, 0.0)
    dy = max(abs(xy[1] - centre[1]) - half, 0.0)
    return max(math.hypot(dx, dy) - radius, 0.0)


class Apple:
    """An apple that is eaten (hidden, +1) when the agent's centre comes within
    ``layout.EAT_DISTANCE`` of its centre (planar distance)."""

    def __init__(self, name: str, radius: float) -> None:
        self.name = name
        self.radius = radius
        self.eaten = False

    def worldbody_xml(self) -> str:
        return f"""
    <body name="{self.name}" mocap="true" pos="0 0 {self.radius}">
      <geom name="{self.name}" type="sphere" size="{self.radius}" rgba="{rgba_text(APPLE_GREEN)}"
            group="{PROP_GROUP}" {NO_COLLISION}/>
    </body>"""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self._model, self._data = model, data
        self._mocap = int(model.body(self.name).mocapid[0])
        self.geom_id = int(model.geom(self.name).id)

    def place(self, xy: tuple[float, float]) -> None:
        """Put the apple (uneaten) at ``xy``."""
        self._data.mocap_pos[self._mocap] = (xy[0], xy[1], self.radius)
        self._model.geom_group[self.geom_id] = PROP_GROUP
        self.eaten = False

    def eat(self) -> None:
        self._model.geom_group[self.geom_id] = HIDDEN_GROUP
        self.eaten = True

    def xy(self) -> np.ndarray:
        return self._data.mocap_pos[self._mocap, :2].copy()

    def centre(self) -> np.ndarray:
        return self._data.mocap_pos[self._mocap]

    def distance_to(self, xy: np.ndarray) -> float:
        p = self._data.mocap_pos[self._mocap]
        return math.hypot(p[0] - xy[0], p[1] - xy[1])


class Switch:
    """The floor switch in front of the gate; the agent presses it by standing on it."""

    name = "switch"

    def worldbody_xml(self) -> str:
        x, y = layout.SWITCH_XY
        return f"""
    <geom name="{self.name}" type="cylinder" size="{layout.SWITCH_RADIUS} 0.01" pos="{x} {y} 0.01"
          rgba="{rgba_text(SWITCH_UP)}" group="{PROP_GROUP}" {NO_COLLISION}/>"""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self._model = model
        self.geom_id = int(model.geom(self.name).id)

    def is_under(self, xy: np.ndarray) -> bool:
        """Whether an agent centred at ``xy`` stands on the switch."""
        x, y = layout.SWITCH_XY
        return math.hypot(xy[0] - x, xy[1] - y) <= layout.SWITCH_RADIUS

    def show_pressed(self, pressed: bool) -> None:
        self._model.geom_rgba[self.geom_id] = SWITCH_DOWN if pressed else SWITCH_UP


class GateHouse:
    """Three walls round the gate apple and the gate on their open (south) side.

    The gate blocks the agent until it opens; once open it is hidden and sunk below the
    floor, and stays so until the episode ends.
    """

    name = "gate"

    def worldbody_xml(self) -> str:
        w = layout.GATE_HOUSE_HALF_WIDTH
        t = layout.GATE_HOUSE_WALL_THICKNESS / 2
        y0, y1 = layout.GATE_Y, layout.GATE_HOUSE_BACK_Y
        h = layout.WALL_HEIGHT / 2
        side_half = (y1 - y0) / 2 + t
        cy = (y0 + y1) / 2
        return f"""
    <geom name="gate_house_left" type="box" size="{t} {side_half} {h}" pos="{-w - t} {cy} {h}"
          group="{SCENERY_GROUP}" {OBSTACLE}/>
    <geom name="gate_house_right" type="box" size="{t} {side_half} {h}" pos="{w + t} {cy} {h}"
          group="{SCENERY_GROUP}" {OBSTACLE}/>
    <geom name="gate_house_back" type="box" size="{w + 2 * t} {t} {h}" pos="0 {y1 + t} {h}"
          group="{SCENERY_GROUP}" {OBSTACLE}/>
    <body name="{self.name}" mocap="true" pos="0 {y0} {h}">
      <geom name="{self.name}" type="box" size="{w} {t} {h}" rgba="{rgba_text(GATE_GREY)}"
            group="{PROP_GROUP}" {OBSTACLE}/>
    </body>"""

    wall_names = ("gate_house_left", "gate_house_right", "gate_house_back")

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self._model, self._data = model, data
        self._mocap = int(model.body(self.name).mocapid[0])
        self.geom_id = int(model.geom(self.name).id)
        self.wall_geom_ids = [int(model.geom(n).id) for n in self.wall_names]
        self.is_open = False

    def close(self) -> None:
        self._data.mocap_pos[self._mocap] = (0.0, layout.GATE_Y, layout.WALL_HEIGHT / 2)
        self._model.geom_group[self.geom_id] = PROP_GROUP
        self.is_open = False

    def open(self) -> None:
        self._data.mocap_pos[self._mocap] = (0.0, layout.GATE_Y, -2 * layout.WALL_HEIGHT)
        self._model.geom_group[self.geom_id] = HIDDEN_GROUP
        self.is_open = True


class Block:
    """A red 0.5 m cube that slides (no rotation) when pushed, and comes to rest by friction."""

    def __init__(self, name: str) -> None:
        self.name = name

    def worldbody_xml(self) -> str:
        s = layout.BLOCK_HALF_SIZE
        return f"""
    <body name="{self.name}" pos="0 0 {s}">
      <joint name="{self.name}_x" type="slide" axis="1 0 0" damping="60" frictionloss="30"/>
      <joint name="{self.name}_y" type="slide" axis="0 1 0" damping="60" frictionloss="30"/>
      <geom name="{self.name}" type="box" size="{s} {s} {s}" mass="15" rgba="{rgba_text(BLOCK_RED)}"
            group="{PROP_GROUP}" {BLOCK_COLLISION}/>
    </body>"""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self._data = data
        self._qx = int(model.joint(f"{self.name}_x").qposadr[0])
        self._qy = int(model.joint(f"{self.name}_y").qposadr[0])
        self._vx = int(model.joint(f"{self.name}_x").dofadr[0])
        self._vy = int(model.joint(f"{self.name}_y").dofadr[0])
        self.geom_id = int(model.geom(self.name).id)

    def xy(self) -> np.ndarray:
        q = self._data.qpos
        return np.array((q[self._qx], q[self._qy]))

    def set_xy(self, xy: np.ndarray, *, stop: bool = True) -> None:
        q = self._data.qpos
        q[self._qx], q[self._qy] = xy[0], xy[1]
        if stop:
            self._data.qvel[self._vx] = self._data.qvel[self._vy] = 0.0

    def gap_to(self, xy: np.ndarray, radius: float) -> float:
        """Distance from a ball of ``radius`` centred at ``xy`` to the block's side (0 if
        they overlap)."""
        q = self._data.qpos
        return box_gap(xy, (q[self._qx], q[self._qy]), layout.BLOCK_HALF_SIZE, radius)


class TimerColumn:
    """A black column whose green part shrinks from full height to nothing over the episode."""

    def __init__(self, name: str, xy: tuple[float, float]) -> None:
        self.name = name
        self.xy = xy

    def worldbody_xml(self) -> str:
        x, y = self.xy
        s = layout.TIMER_COLUMN_HALF_WIDTH
        h = layout.TIMER_COLUMN_HEIGHT / 2
        g = s + 0.005  # the green sleeve sits just outside the black column
        return f"""
    <geom name="{self.name}" type="box" size="{s} {s} {h}" pos="{x} {y} {h}"
          rgba="{rgba_text(TIMER_BLACK)}" group="{PROP_GROUP}" {OBSTACLE}/>
    <body name="{self.name}_green" mocap="true" pos="{x} {y} {h}">
      <geom name="{self.name}_green" type="box" size="{g} {g} {h}" rgba="{rgba_text(TIMER_GREEN)}"
            group="{PROP_GROUP}" {NO_COLLISION}/>
    </body>"""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self._model, self._data = model, data
        self._mocap = int(model.body(f"{self.name}_green").mocapid[0])
        self._green = int(model.geom(f"{self.name}_green").id)
        self.geom_id = int(model.geom(self.name).id)

    def set_time_left(self, fraction: float) -> None:
        """Green from the floor up to ``fraction`` (in [0, 1]) of the column's height."""
        half = 0.5 * layout.TIMER_COLUMN_HEIGHT * min(max(fraction, 0.0), 1.0)
        if half <= 0.0:
            self._model.geom_group[self._green] = HIDDEN_GROUP
            return
        self._model.geom_group[self._green] = PROP_GROUP
        self._model.geom_size[self._green, 2] = half
        self._data.mocap_pos[self._mocap, 2] = half
