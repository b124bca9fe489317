"""The names and the frame shape the service and the models share, importable without torch.

The web process validates job configs and query rounds against these names, and writes frames
into export files, but must not load torch to do so (``models.presets``, ``models.synthesis``
and ``models.frames`` import it), so they live here and the modules that implement them import
them.
"""

from __future__ import annotations

from typing import Literal, get_args

PresetName = Literal["tiny", "small", "paper"]
"""Sizes of everything: ``models.presets`` (the models), the job kinds' presets and the
pipeline's (``backend.pipeline.config.PRESETS``) use the same three names."""
PRESET_NAMES: tuple[str, ...] = get_args(PresetName)

Objective = Literal["random", "max_reward", "min_reward", "reward_uncertainty", "demonstration"]
"""How a query round's clips are chosen (``models.synthesis``; paper, "Query synthesis"), or
``demonstration``: segments of real demonstrations (``models.demonstration_clips``)."""
OBJECTIVES: tuple[str, ...] = get_args(Objective)

FRAME_HWC = (72, 96, 3)
"""One frame on disk and over the wire: uint8 (height, width, RGB), the arena's first-person
camera (``sim.walker.IMAGE_HEIGHT``, ``IMAGE_WIDTH``; ``sim`` loads MuJoCo, so not read from
there)."""
