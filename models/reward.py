"""The reward model of the paper's appendix "Reward model" and an ensemble of seeds.

Architecture: the residual network (channels [16, 32, 32], two residual blocks per stage) with
dropout 0.1 after each stage conv, after the first conv of each block and after each residual
sum; then ReLU, flatten, linear 128, dropout, ReLU, linear 128, dropout, linear 1. Input one
frame (B, 3, 72, 96) in [0, 1]; output one scalar per frame, regressed to sketch values in
[-1, 1].

Parameter count: the pseudocode gives 0.556M at paper sizes (97.6k in the convolutions,
3456 x 128 in the first linear layer), not the 2.2M the appendix's prose states; no reading of
the pseudocode reaches 2.2M without changing its widths, so we follow the pseudocode (see
``tests/models/test_params.py``).

Every reward function used for planning exposes ``rewards(frames (B, K, 3, 72, 96)) -> (B, K)``
(see also :mod:`models.sparse_reward`), so the planner can score imagined sequences without
knowing which kind of reward model it holds.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from models.frames import CHANNELS
from models.layers import Dropout, ResNetTrunk


@dataclass(frozen=True)
class RewardConfig:
    """Sizes of the reward model. Presets change these numbers, never the structure."""

    channels: tuple[int, ...] = (16, 32, 32)
    """Channels of the three stages of the residual network."""
    blocks: int = 2
    """Residual blocks per stage."""
    hidden: tuple[int, ...] = (128, 128)
    """Units of the two hidden linear layers of the head."""
    dropout: float = 0.1
    """Dropout rate everywhere the appendix puts dropout."""


class RewardModel(nn.Module):
    """One frame -> one predicted sketch value."""

    def __init__(self, config: RewardConfig | None = None, in_channels: int = CHANNELS) -> None:
        super().__init__()
        self.config = config = config or RewardConfig()
        self.trunk = ResNetTrunk(in_channels, config.channels, config.blocks, config.dropout)
        layers: list[nn.Module] = [nn.Flatten()]
        prev = self.trunk.out_features
        for i, width in enumerate(config.hidden):
            layers.append(nn.Linear(prev, width))
            layers.append(Dropout(config.dropout))
            # The pseudocode has a ReLU after the first hidden layer only.
            if i == 0:
                layers.append(nn.ReLU())
            prev = width
        self.head = nn.Sequential(*layers)
        self.out = nn.Linear(prev, 1)
        self.channels_last = False

    def use_channels_last(self, enabled: bool = True) -> RewardModel:
        """Store conv weights and feed conv inputs channels-last (faster with oneDNN/cuDNN)."""
        fmt = torch.channels_last if enabled else torch.contiguous_format
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                m.to(memory_format=fmt)
        self.channels_last = enabled
        return self

    def features(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, C, 72, 96) -> (B, hidden[-1]) penultimate features."""
        if self.channels_last:
            frames = frames.contiguous(memory_format=torch.channels_last)
        return self.head(self.trunk(frames))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """frames (B, 3, 72, 96) in [0, 1] -> predicted reward (B,)."""
        return self.out(self.features(frames)).squeeze(-1)

    def rewards(self, frames: torch.Tensor, history: torch.Tensor | None = None) -> torch.Tensor:
        """Rewards of frame sequences: (B, K, 3, 72, 96) -> (B, K). ``history`` is ignored
        (one frame is enough); it exists so every reward function takes the same arguments."""
        b, k = frames.shape[:2]
        return self(frames.reshape(b * k, *frames.shape[2:])).reshape(b, k)


class RewardEnsemble(nn.Module):
    """Several reward models trained with different seeds on the same sketches.

    Call ``.eval()`` before planning so dropout is off; gradients flow through ``predict``.
    """

    def __init__(self, members: list[RewardModel]) -> None:
        super().__init__()
        if not members:
            raise ValueError("a RewardEnsemble needs at least one member")
        self.members = nn.ModuleList(members)

    def __len__(self) -> int:
        return len(self.members)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """frames (B, 3, 72, 96) -> every member's prediction (M, B)."""
        return torch.stack([m(frames) for m in self.members])

    def predict(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """frames (B, 3, 72, 96) -> (mean (B,), std (B,)) over members (population std: 0 for
        a single member)."""
        preds = self(frames)
        return preds.mean(0), preds.std(0, correction=0)

    def rewards(self, frames: torch.Tensor, history: torch.Tensor | None = None) -> torch.Tensor:
        """Mean reward of frame sequences: (B, K, 3, 72, 96) -> (B, K)."""
        b, k = frames.shape[:2]
        mean, _ = self.predict(frames.reshape(b * k, *frames.shape[2:]))
        return mean.reshape(b, k)
