"""Ground-truth object masks of the first-person view, from MuJoCo's segmentation rendering.

A :class:`SegmentationRenderer` draws the agent's camera at the observation's size with the
observation's geom groups (so eaten apples, the open gate and the agent's own body are absent
exactly as in the RGB frame), with every geom in a flat colour that encodes its id. It has
its own renderer and GL context, made on the first call, so the RGB step costs the same
whether or not anyone asks for masks. ``ArenaEnv.render_segmentation()`` holds one per
environment; :func:`segment_trajectory` re-runs a recorded trajectory from its seed and
actions and returns the masks of every frame.

Classes (``CLASSES``; index = the value in :attr:`Segmentation.classes`):
    none (0, no geom: nothing should be left uncovered, the sky walls surround the arena),
    sky, floor, wall (the arena's walls, blocks variants), edge (the dark ground below the
    platform, cliff variants), gate_house (the three walls round the gate apple, wall-coloured),
    gate (the grey gate itself), switch, apple, timer (a timer column: black core and green
    sleeve), block, agent (the agent's body; never in the first-person view).
``OBJECT_CLASSES`` are the props a viewer must see: apple, block, timer, switch, gate.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from sim import walker
from sim.rendering import CameraRenderer

CLASSES: tuple[str, ...] = (
    "none",
    "sky",
    "floor",
    "wall",
    "edge",
    "gate_house",
    "gate",
    "switch",
    "apple",
    "timer",
    "block",
    "agent",
)
CLASS_ID: dict[str, int] = {name: i for i, name in enumerate(CLASSES)}
OBJECT_CLASSES: tuple[str, ...] = ("apple", "block", "timer", "switch", "gate")

#: The first-person camera's geom groups (the same as ``sim.env``'s RGB observation).
FIRST_PERSON_GROUPS = (1, 1, 1, 0, 0, 0)

# Geom name -> class, first match wins; exact names before prefixes.
_EXACT = {
    "floor": "floor",
    "abyss": "edge",
    "gate": "gate",
    "switch": "switch",
    "gate_apple": "apple",
    "agent_body": "agent",
    "agent_nose": "agent",
}
_PREFIXES = (
    ("sky_", "sky"),
    ("wall_", "wall"),
    ("gate_house_", "gate_house"),
    ("apple_", "apple"),
    ("timer_", "timer"),
    ("base_block", "block"),
    ("offset_block", "block"),
)


def geom_class(name: str) -> str:
    """The class of the geom called ``name``; ValueError for a geom no rule covers."""
    if name in _EXACT:
        return _EXACT[name]
    for prefix, cls in _PREFIXES:
        if name.startswith(prefix):
            return cls
    raise ValueError(
        f"geom {name!r} has no segmentation class; add its name to sim.segmentation._EXACT "
        "or _PREFIXES"
    )


def geom_classes(model: mujoco.MjModel) -> np.ndarray:
    """``(ngeom,)`` uint8: the class id of every geom of ``model``."""
    return np.array(
        [CLASS_ID[geom_class(model.geom(i).name)] for i in range(model.ngeom)], dtype=np.uint8
    )


@dataclass
class Segmentation:
    """What the first-person camera sees, per pixel.

    ``classes``: ``(..., 72, 96)`` uint8 class ids (``CLASSES``); ``instances``: the same shape
    int32 geom ids, -1 where no geom is drawn. A leading axis stacks the frames of a trajectory.
    """

    classes: np.ndarray
    instances: np.ndarray

    def mask(self, *names: str) -> np.ndarray:
        """Bool mask of the pixels of any of the classes ``names`` (default ``OBJECT_CLASSES``)."""
        return class_mask(self.classes, names or OBJECT_CLASSES)

    def objects(self) -> np.ndarray:
        """Bool mask of the props a viewer must see (``OBJECT_CLASSES``)."""
        return self.mask(*OBJECT_CLASSES)

    def object_instances(self) -> np.ndarray:
        """``instances`` with -1 wherever the pixel is not an object (``OBJECT_CLASSES``)."""
        return np.where(self.objects(), self.instances, -1).astype(np.int32)

    def visible(self, names: Iterable[str] = OBJECT_CLASSES) -> set[int]:
        """Geom ids of the classes ``names`` with at least one pixel (all frames together)."""
        ids = np.unique(self.instances[class_mask(self.classes, tuple(names))])
        return {int(i) for i in ids}

    def class_names(self) -> set[str]:
        """Names of the classes with at least one pixel."""
        return {CLASSES[int(c)] for c in np.unique(self.classes)}


def class_mask(classes: np.ndarray, names: Iterable[str]) -> np.ndarray:
    """Bool mask of the pixels of ``classes`` (class ids) that belong to any of ``names``."""
    wanted = np.zeros(len(CLASSES), dtype=bool)
    for n in names:
        if n not in CLASS_ID:
            raise ValueError(f"unknown class {n!r}; classes are {', '.join(CLASSES)}")
        wanted[CLASS_ID[n]] = True
    return wanted[classes]


class SegmentationRenderer:
    """Class and geom-id masks of the first-person camera of one arena model.

    Make one per environment (``env.unwrapped.render_segmentation()`` does), call
    :meth:`render` with current kinematics (after ``reset``/``step`` they are), and
    :meth:`close` it. Its GL context is its own, never the RGB renderer's shared one.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self._model = model
        lut = np.zeros(model.ngeom + 1, dtype=np.uint8)  # index -1 (no geom) -> "none"
        lut[: model.ngeom] = geom_classes(model)
        self._class_of = lut
        self._renderer = CameraRenderer(
            model,
            walker.Walker.camera,
            width=walker.IMAGE_WIDTH,
            height=walker.IMAGE_HEIGHT,
            geomgroups=FIRST_PERSON_GROUPS,
            segmentation=True,
        )

    @property
    def geom_class_ids(self) -> np.ndarray:
        """``(ngeom,)`` uint8 class id of every geom (a copy)."""
        return self._class_of[:-1].copy()

    def render(self, data: mujoco.MjData) -> Segmentation:
        """The segmentation of ``data``'s first-person view."""
        ids = self._renderer.render_geom_ids(data)
        return Segmentation(classes=self._class_of[ids], instances=ids)

    def close(self) -> None:
        """Free the GL resources (idempotent)."""
        self._renderer.close()


@dataclass
class SegmentedTrajectory:
    """A re-run trajectory: its RGB frames and their segmentation, T+1 of each."""

    frames: np.ndarray  #: (T+1, 72, 96, 3) uint8, frames[0] from reset
    segmentation: Segmentation  #: classes and instances (T+1, 72, 96)
    infos: list[dict[str, Any]]


def segment_trajectory(
    name: str, seed: int, actions: Any, *, env: Any = None, frames: bool = True
) -> SegmentedTrajectory:
    """Re-run variant ``name`` from ``reset(seed=seed)`` through ``actions`` (T, 2) and
    segment every frame (the convention of ``sim.replay``: T actions, T+1 frames).

    ``env`` reuses an environment of that variant (reset, not closed). With
    ``frames=False`` no RGB frame is rendered (``frames`` is then all zeros); the masks
    and the physics are the same either way. If the episode ends before the actions do, the
    rest of the actions are ignored and fewer frames come back.
    """
    from sim.variants import check_variant, make

    check_variant(name)
    a = np.asarray(actions, dtype=np.float32).reshape(-1, 2)
    own = env is None
    if env is None:
        env = make(name, render_observations=frames)
    elif getattr(env.unwrapped, "variant", name) != name:
        raise ValueError(f"env is variant {env.unwrapped.variant!r}, not {name!r}")
    base = env.unwrapped
    try:
        observation, info = env.reset(seed=int(seed))
        rgb, infos, segs = [observation], [info], [base.render_segmentation()]
        for action in a:
            observation, _, terminated, truncated, info = env.step(action)
            rgb.append(observation)
            infos.append(info)
            segs.append(base.render_segmentation())
            if terminated or truncated:
                break
    finally:
        if own:
            env.close()
    return SegmentedTrajectory(
        frames=np.stack(rgb),
        segmentation=Segmentation(
            classes=np.stack([s.classes for s in segs]),
            instances=np.stack([s.instances for s in segs]),
        ),
        infos=infos,
    )
