"""Building blocks shared by the dynamics model, the reward model and the sparse classifier."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from models.frames import HEIGHT, WIDTH


def pooled_size(size: int, stages: int) -> int:
    """Spatial size after ``stages`` max-pools of window 3, stride 2, 'SAME' padding."""
    for _ in range(stages):
        size = (size + 1) // 2
    return size


def max_pool_3x3_s2(x: torch.Tensor) -> torch.Tensor:
    """``F.max_pool2d(x, 3, stride=2, padding=1)`` for even H and W, from element-wise maxima.

    Output (i, j) is the maximum over input rows 2i-1..2i+1 and columns 2j-1..2j+1; taking
    the rows first reads long contiguous runs of channels-last memory. Bit-identical values
    (a maximum is exact), 1.3-2x faster on this CPU in bf16 than PyTorch's pooling kernel,
    which also computes the argmax indices for a backward pass that inference never runs.
    """
    n, c, h, w = x.shape
    if h % 2 or w % 2 or h < 4 or w < 4:
        return F.max_pool2d(x, 3, stride=2, padding=1)
    rows = torch.maximum(x[:, :, 0::2], x[:, :, 1::2])  # rows 2i and 2i+1
    rows[:, :, 1:] = torch.maximum(rows[:, :, 1:], x[:, :, 1 : h - 2 : 2])  # and 2i-1
    out = torch.maximum(rows[:, :, :, 0::2], rows[:, :, :, 1::2])
    out[:, :, :, 1:] = torch.maximum(out[:, :, :, 1:], rows[:, :, :, 1 : w - 2 : 2])
    return out


class MaxPool3x3s2(nn.Module):
    """The appendix's max-pool (window 3, stride 2, 'SAME'-style padding of 1).

    Without autograd (planning, evaluation, imagined clips) it uses
    :func:`max_pool_3x3_s2`; when gradients flow (training, query synthesis) PyTorch's own
    pooling and its backward, exactly as ``nn.MaxPool2d(3, 2, 1)``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, H, W) -> (N, C, ceil(H / 2), ceil(W / 2))"""
        if torch.is_grad_enabled() and x.requires_grad:
            return F.max_pool2d(x, 3, stride=2, padding=1)
        return max_pool_3x3_s2(x)


class Dropout(nn.Dropout):
    """``nn.Dropout`` whose CPU masks come from NumPy's SFC64 generator.

    PyTorch's CPU ``bernoulli_`` draws one Mersenne-Twister number per element, about
    8 ns each here: the masks of the reward model's nine full-resolution dropouts were half
    of its training step. 32 random bits per element from ``SFC64.random_raw`` and one
    comparison cost about 1.3 ns. The same dropout: each element kept with probability
    ``1 - p`` (to within 2**-32) and scaled by ``1 / (1 - p)``, gradients through the same
    mask. The generator is seeded from PyTorch's default generator on every call, so
    ``torch.manual_seed`` makes the masks reproducible. Other devices (CUDA's fused
    dropout) and the ``inplace`` form use ``F.dropout``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(any shape) -> the same shape and memory format"""
        if not self.training or self.p == 0.0:
            return x
        if (
            x.device.type != "cpu"
            or x.dtype not in (torch.float16, torch.bfloat16, torch.float32, torch.float64)
            or self.inplace
            or not 0.0 < self.p < 1.0
        ):
            return F.dropout(x, self.p, True, self.inplace)
        return x * dropout_noise(x, self.p)


def dropout_noise(x: torch.Tensor, p: float) -> torch.Tensor:
    """Zeros with probability ``p``, else ``1 / (1 - p)``, shaped and laid out like ``x``."""
    if (
        x.dim() == 4
        and not x.is_contiguous()
        and x.is_contiguous(memory_format=torch.channels_last)
    ):
        n, c, h, w = x.shape
        order, inverse = (n, h, w, c), (0, 3, 1, 2)
    else:
        order, inverse = tuple(x.shape), tuple(range(x.dim()))
    count = x.numel()
    seed = int(torch.randint(0, 2**63 - 1, (), dtype=torch.int64).item())
    bits = np.random.SFC64(seed).random_raw((count + 1) // 2).view(np.uint32)[:count]
    keep = (bits >= np.uint32(round(p * 2**32))).view(np.uint8)
    # 0 or the bit pattern of 1 / (1 - p) in x's dtype, by an integer multiply in NumPy
    # (which has no bfloat16): 15x faster than torch.where on two scalars.
    scale = torch.tensor(1.0 / (1.0 - p), dtype=x.dtype)
    size = scale.element_size()
    pattern = scale.view(_SIGNED[size]).item() % 2 ** (8 * size)
    noise = torch.from_numpy(keep * _UNSIGNED[size](pattern)).view(x.dtype)
    return noise.view(order).permute(inverse)


_SIGNED = {2: torch.int16, 4: torch.int32, 8: torch.int64}
_UNSIGNED = {2: np.uint16, 4: np.uint32, 8: np.uint64}


class ResidualBlock(nn.Module):
    """``x + conv(relu(conv(relu(x))))`` with optional dropout after the first conv and after
    the sum (the reward model's placement; the dynamics encoder uses no dropout)."""

    def __init__(self, channels: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.drop = Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, H, W) -> (N, C, H, W)"""
        y = self.drop(self.conv1(torch.relu(x)))
        y = self.conv2(torch.relu(y))
        return self.drop(x + y)


class ResNetTrunk(nn.Module):
    """The appendix's residual network: per stage ``conv3x3 -> max_pool(3, 2) -> blocks``,
    then a final ReLU. Channels (16, 32, 32) with two blocks per stage at paper scale."""

    def __init__(
        self,
        in_channels: int,
        channels: tuple[int, ...],
        blocks_per_stage: int,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_channels
        for c in channels:
            layers.append(nn.Conv2d(prev, c, 3, padding=1))
            if dropout > 0:
                layers.append(Dropout(dropout))
            layers.append(MaxPool3x3s2())
            layers.extend(ResidualBlock(c, dropout) for _ in range(blocks_per_stage))
            prev = c
        layers.append(nn.ReLU())
        self.net = nn.Sequential(*layers)
        self.out_channels = prev
        self.out_height = pooled_size(HEIGHT, len(channels))
        self.out_width = pooled_size(WIDTH, len(channels))

    @property
    def out_features(self) -> int:
        """Size of the flattened output."""
        return self.out_channels * self.out_height * self.out_width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C_in, 72, 96) -> (N, C_out, H', W')"""
        return self.net(x)
