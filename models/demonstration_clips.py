"""Demonstration clips: segments of real demonstrations, published for sketching.

Not in the paper, which sketches imagined clips only. Made for the ``small`` learned
simulator, which never draws a red block close up, so that a reward model sees real close-up
blocks sketched -1; one side-by-side measurement did not show it making the agent safer, so
the pipeline's ``small`` and ``paper`` presets run without it
(docs/results/learned-simulator-runs.md, "Sketches of real frames near the blocks";
docs/pipeline.md says what is still open). A demonstration clip is
``clip_frames`` consecutive real frames of a demonstration and the actions that made them;
its provenance has the same ``start_state`` as an imagined clip's (the demonstration and the
frames before the clip), so the sketch queue, the simulated sketcher (which replays the
demonstration's first ``prefix_frames - 1`` actions, then the clip's) and the reward model's
training take it unchanged.

Segments are drawn with :func:`draw_segments`: a share ``near_hazard_share`` of them among the
segments in which the demonstration came within ``near_hazard_distance`` metres of a hazard,
as the arena recorded it (``distance_to_hazard`` in the demonstration's stored infos: the
stand-in for contractors who flag the moments they went close to a block or the edge), the
rest uniformly over all segments. The draw depends on ``seed`` and the demonstrations only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from models.data import TrajectorySource


@dataclass(frozen=True)
class Segment:
    """One demonstration clip: frames ``[prefix_frames, prefix_frames + clip_frames)``."""

    trajectory: str
    """The demonstration's id in the source."""
    prefix_frames: int
    """Real frames before the clip (at least 1: the start frame)."""
    near_hazard: bool
    """Drawn among the segments that come near a hazard."""


def _distances(infos: list[Mapping[str, Any]] | None, frames: int) -> np.ndarray:
    if not infos or len(infos) != frames:
        return np.full(frames, np.inf)
    return np.array([float(i.get("distance_to_hazard", np.inf)) for i in infos])


def near_hazard_frames(
    source: TrajectorySource, distance: float, trajectories: list[int] | None = None
) -> list[tuple[int, int]]:
    """(trajectory index, frame index) of every frame after the first at which the arena
    recorded the demonstration closer than ``distance`` metres to a hazard (none for a
    demonstration stored without its infos)."""
    lengths = np.asarray(source.steps()) + 1
    near: list[tuple[int, int]] = []
    for i in range(len(lengths)) if trajectories is None else trajectories:
        close = np.flatnonzero(_distances(source[i].infos, int(lengths[i])) < distance)
        near += [(i, int(t)) for t in close if t >= 1]
    return near


def draw_segments(
    source: TrajectorySource,
    num: int,
    clip_frames: int,
    *,
    near_hazard_share: float,
    near_hazard_distance: float,
    seed: int,
) -> list[Segment]:
    """``num`` segments of ``clip_frames`` frames (with at least one frame before each).

    A segment is "near a hazard" when one of its frames is closer than
    ``near_hazard_distance`` to one; ``round(num * near_hazard_share)`` of the segments are
    drawn among those (uniformly over such frames, the segment placed uniformly around the
    frame), or fewer when the demonstrations have none; the rest uniformly over all segments.
    """
    if not 0.0 <= near_hazard_share <= 1.0:
        raise ValueError(f"near_hazard_share must be in [0, 1], got {near_hazard_share}")
    ids = list(source.ids)
    lengths = np.asarray(source.steps()) + 1
    usable = [i for i, n in enumerate(lengths) if n >= clip_frames + 1]
    if not usable:
        raise ValueError(
            f"no demonstration has the {clip_frames + 1} frames a {clip_frames}-frame clip "
            "needs (the clip and one frame before it)"
        )
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xDE30]))
    want_near = round(num * near_hazard_share)
    near = near_hazard_frames(source, near_hazard_distance, usable) if want_near else []
    weights = lengths[usable] - clip_frames  # segments per demonstration
    segments = []
    for k in range(num):
        if k < want_near and near:
            i, t = near[int(rng.integers(len(near)))]
            lo = max(1, t - clip_frames + 1)
            hi = min(t, int(lengths[i]) - clip_frames)
            segments.append(Segment(ids[i], int(rng.integers(lo, hi + 1)), True))
            continue
        i = usable[int(rng.choice(len(usable), p=weights / weights.sum()))]
        prefix = int(rng.integers(1, int(lengths[i]) - clip_frames + 1))
        segments.append(Segment(ids[i], prefix, False))
    return segments


def clip_arrays(
    source: TrajectorySource, segment: Segment, clip_frames: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames (L, 72, 96, 3) uint8, actions (L, 2) float32, start frame) of one segment:
    ``frames[k]`` follows ``actions[k]``, as in an imagined clip."""
    traj = source[source.ids.index(segment.trajectory)]
    p = segment.prefix_frames
    frames = np.asarray(traj.frames[p : p + clip_frames], dtype=np.uint8)
    actions = np.asarray(traj.actions[p - 1 : p - 1 + clip_frames], dtype=np.float32)
    return frames, actions, np.asarray(traj.frames[p - 1], dtype=np.uint8)
