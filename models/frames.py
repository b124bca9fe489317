"""Frame conventions shared by every model.

On disk and over the wire a frame is ``uint8`` with shape ``(..., 72, 96, 3)`` (height, width,
RGB). Inside the models a frame is a float tensor ``(..., 3, 72, 96)`` in ``[0, 1]``. These two
functions are the only place the conversion happens.
"""

from __future__ import annotations

import numpy as np
import torch

from models.vocabulary import FRAME_HWC

HEIGHT, WIDTH, CHANNELS = FRAME_HWC
"""Frame height and width in pixels, and RGB."""
FRAME_SHAPE = (CHANNELS, HEIGHT, WIDTH)
"""Shape of one frame inside the models, channels first."""


def to_tensor(
    frames: np.ndarray | torch.Tensor,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Convert ``uint8 (..., 72, 96, 3)`` frames to float ``(..., 3, 72, 96)`` in [0, 1].

    Accepts a numpy array or a tensor. Float input must already be in [0, 1] (channels last).
    """
    x = torch.as_tensor(frames)
    if x.shape[-3:] != (HEIGHT, WIDTH, CHANNELS):
        raise ValueError(
            f"expected frames of shape (..., {HEIGHT}, {WIDTH}, {CHANNELS}), got "
            f"{tuple(x.shape)}; models take 96x72 RGB frames, channels last on disk"
        )
    if device is not None:
        x = x.to(device)
    if x.dtype == torch.uint8:
        x = x.to(dtype) / 255.0
    else:
        x = x.to(dtype)
    return x.movedim(-1, -3).contiguous()


def to_uint8(frames: torch.Tensor | np.ndarray) -> np.ndarray:
    """Convert float ``(..., 3, 72, 96)`` frames in [0, 1] to ``uint8 (..., 72, 96, 3)`` numpy."""
    x = torch.as_tensor(frames).detach().float().cpu()
    if x.shape[-3:] != FRAME_SHAPE:
        raise ValueError(
            f"expected frames of shape (..., {CHANNELS}, {HEIGHT}, {WIDTH}), got {tuple(x.shape)}"
        )
    x = (x.clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)
    return x.movedim(-3, -1).contiguous().numpy()
