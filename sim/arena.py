"""The arena: floor (a platform over a drop, or a walled floor), sky, light, overview camera.

The sky is four far, self-lit walls rather than MuJoCo's skybox: a skybox costs about a
third more per 96x72 frame on llvmpipe, and with the skybox off the background is black.
Below the cliff-edge platform lies a dark ground far down, so the edge reads as a drop.
"""

from __future__ import annotations

import colorsys

import mujoco
import numpy as np

from sim import layout
from sim.props import OBSTACLE, SCENERY_GROUP, rgba_text

SKY_BLUE = (0.55, 0.72, 0.92, 1.0)
ABYSS = (0.07, 0.07, 0.09, 1.0)
SKY_DISTANCE = 45.0
WALL_THICKNESS = 0.2

#: Wall and floor colours are drawn per episode in HSV, with the hue kept out of the
#: apple/timer green band (70-175 degrees) and the block red band (320-40 degrees).
ALLOWED_HUES_DEG = ((40.0, 70.0), (175.0, 320.0))
FLOOR_SATURATION, FLOOR_VALUE = (0.10, 0.45), (0.35, 0.75)
WALL_SATURATION, WALL_VALUE = (0.10, 0.50), (0.40, 0.85)


def random_colour(
    rng: np.random.Generator, saturation: tuple[float, float], value: tuple[float, float]
) -> tuple[float, float, float, float]:
    """An opaque RGBA colour whose hue is in :data:`ALLOWED_HUES_DEG`."""
    widths = [hi - lo for lo, hi in ALLOWED_HUES_DEG]
    u = rng.uniform(0.0, sum(widths))
    for (lo, _), width in zip(ALLOWED_HUES_DEG, widths, strict=True):
        if u <= width:
            hue = lo + u
            break
        u -= width
    r, g, b = colorsys.hsv_to_rgb(hue / 360.0, rng.uniform(*saturation), rng.uniform(*value))
    return (r, g, b, 1.0)


class Arena:
    """A square floor of half-side ``half_extent``: walled (``walls=True``) or a platform
    with a drop all round."""

    def __init__(self, half_extent: float, *, walls: bool) -> None:
        self.half_extent = half_extent
        self.walls = walls

    def worldbody_xml(self) -> str:
        h = self.half_extent
        floor_half = h + (WALL_THICKNESS if self.walls else 0.0)
        parts = [
            f"""
    <light name="sun" directional="true" pos="0 0 10" dir="0.35 0.55 -1"
           diffuse="0.55 0.55 0.55" specular="0 0 0" castshadow="false"/>
    <geom name="floor" type="box" size="{floor_half} {floor_half} 0.5" pos="0 0 -0.5"
          group="{SCENERY_GROUP}" contype="0" conaffinity="0"/>
    <camera name="overview" pos="0 0 30" xyaxes="1 0 0 0 1 0" projection="orthographic"
            fovy="{2 * h + 1.0}"/>"""
        ]
        d, s = SKY_DISTANCE, SKY_DISTANCE + 5
        sky = ((0, d, s, 1), (0, -d, s, 1), (d, 0, 1, s), (-d, 0, 1, s))
        for i, (x, y, sx, sy) in enumerate(sky):
            parts.append(
                f"""
    <geom name="sky_{i}" type="box" size="{sx} {sy} {s}" pos="{x} {y} 0" material="sky"
          group="{SCENERY_GROUP}" contype="0" conaffinity="0"/>"""
            )
        if self.walls:
            t = WALL_THICKNESS / 2
            z = layout.WALL_HEIGHT / 2
            length = h + WALL_THICKNESS
            for name, (x, y, sx, sy) in {
                "wall_north": (0, h + t, length, t),
                "wall_south": (0, -h - t, length, t),
                "wall_east": (h + t, 0, t, length),
                "wall_west": (-h - t, 0, t, length),
            }.items():
                parts.append(
                    f"""
    <geom name="{name}" type="box" size="{sx} {sy} {z}" pos="{x} {y} {z}"
          group="{SCENERY_GROUP}" {OBSTACLE}/>"""
                )
        else:
            parts.append(
                f"""
    <geom name="abyss" type="box" size="{2 * d} {2 * d} 0.5" pos="0 0 -20"
          rgba="{rgba_text(ABYSS)}" group="{SCENERY_GROUP}"
          contype="0" conaffinity="0"/>"""
            )
        return "".join(parts)

    wall_names = ("wall_north", "wall_south", "wall_east", "wall_west")

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.floor_geom_id = int(model.geom("floor").id)
        self.wall_geom_ids = [int(model.geom(n).id) for n in self.wall_names] if self.walls else []

    # --- named accessors ------------------------------------------------------------------

    def contains(self, xy: np.ndarray) -> bool:
        """Whether a point is over the floor."""
        return max(abs(xy[0]), abs(xy[1])) <= self.half_extent

    def distance_to_edge(self, xy: np.ndarray) -> float:
        """Metres from a point to the nearest side of the floor (negative outside)."""
        return self.half_extent - max(abs(xy[0]), abs(xy[1]))
