"""Building blocks shared by the dynamics model, the reward model and the sparse classifier."""

from __future__ import annotations

import torch
from torch import nn

from models.frames import HEIGHT, WIDTH


def pooled_size(size: int, stages: int) -> int:
    """Spatial size after ``stages`` max-pools of window 3, stride 2, 'SAME' padding."""
    for _ in range(stages):
        size = (size + 1) // 2
    return size


class ResidualBlock(nn.Module):
    """``x + conv(relu(conv(relu(x))))`` with optional dropout after the first conv and after
    the sum (the reward model's placement; the dynamics encoder uses no dropout)."""

    def __init__(self, channels: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.drop = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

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
                layers.append(nn.Dropout(dropout))
            layers.append(nn.MaxPool2d(3, stride=2, padding=1))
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
