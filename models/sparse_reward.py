"""Sparse-feedback baseline (paper, "ReQueST using sparse feedback"): a classifier of stacks of
5 consecutive frames into three labels, whose expected value is the reward for planning.

Labels and values (:data:`LABELS`, :data:`LABEL_VALUES`): ``good`` (the agent is eating an
apple) = +1, ``unsafe`` (near the cliff edge or a block) = -1, ``neutral`` = 0. Reward of a
stack = sum_label p(label | stack) * value(label) = p(good) - p(unsafe).

Network: the reward model's residual trunk and head (:class:`models.reward.RewardModel`) with
the 5 frames concatenated along channels (15 input channels, oldest frame first) and 3 logits
out.

Feeding a planner: :meth:`SparseRewardClassifier.rewards` takes a sequence of frames
(B, K, 3, 72, 96) and scores each frame k with the stack ``frames[k-4 .. k]``; the first four
steps borrow their missing earlier frames from ``history`` (B, H, 3, 72, 96), the real
observations just before the sequence (the last frames the encoder saw), or, without history,
repeat the first frame. :func:`make_stacks` does the same for a single clip.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from models.frames import CHANNELS
from models.reward import RewardConfig, RewardModel

LABELS = ("good", "unsafe", "neutral")
"""Class index -> name."""
LABEL_VALUES = (1.0, -1.0, 0.0)
"""Class index -> reward value used for planning."""
GOOD, UNSAFE, NEUTRAL = 0, 1, 2


@dataclass(frozen=True)
class SparseRewardConfig:
    """Sizes of the sparse-feedback classifier."""

    stack: int = 5
    """Consecutive frames per input (the paper's 5: eating needs temporal context)."""
    trunk: RewardConfig = RewardConfig()
    """Residual trunk and head sizes (the reward model's)."""


def make_stacks(
    frames: torch.Tensor, stack: int, history: torch.Tensor | None = None
) -> torch.Tensor:
    """Sliding stacks ending at each frame.

    frames (B, K, C, H, W), history (B, M, C, H, W) or None -> (B, K, stack, C, H, W); stack k
    holds frames k-stack+1 .. k (oldest first), earlier ones taken from the end of ``history``
    and, where that runs out, copies of the oldest available frame.
    """
    seq = frames if history is None else torch.cat([history, frames], dim=1)
    pad = stack - 1
    seq = torch.cat([seq[:, :1].expand(-1, pad, *seq.shape[2:]), seq], dim=1)
    k = frames.shape[1]
    offset = seq.shape[1] - k - pad  # frames[:, 0] is at seq index offset + pad
    idx = (
        offset
        + torch.arange(k, device=frames.device)[:, None]
        + torch.arange(stack, device=frames.device)
    )
    return seq[:, idx]


class SparseRewardClassifier(nn.Module):
    """Stack of frames -> logits over (good, unsafe, neutral)."""

    def __init__(self, config: SparseRewardConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or SparseRewardConfig()
        self.net = RewardModel(config.trunk, in_channels=CHANNELS * config.stack)
        self.net.out = nn.Linear(self.net.out.in_features, len(LABELS))
        self.register_buffer("values", torch.tensor(LABEL_VALUES), persistent=False)

    def use_channels_last(self, enabled: bool = True) -> SparseRewardClassifier:
        """Channels-last convolutions (see :meth:`RewardModel.use_channels_last`)."""
        self.net.use_channels_last(enabled)
        return self

    def forward(self, stacks: torch.Tensor) -> torch.Tensor:
        """stacks (B, stack, 3, 72, 96) -> logits (B, 3)."""
        x = stacks.reshape(stacks.shape[0], -1, *stacks.shape[-2:])
        return self.net.out(self.net.features(x))

    def expected_reward(self, stacks: torch.Tensor) -> torch.Tensor:
        """stacks (B, stack, 3, 72, 96) -> p(good) - p(unsafe) (B,)."""
        return self(stacks).float().softmax(-1) @ self.values

    def rewards(self, frames: torch.Tensor, history: torch.Tensor | None = None) -> torch.Tensor:
        """Rewards of frame sequences: frames (B, K, 3, 72, 96), history (B, M, 3, 72, 96) of
        real frames before them -> (B, K) (see the module docstring)."""
        b, k = frames.shape[:2]
        stacks = make_stacks(frames, self.config.stack, history)
        return self.expected_reward(stacks.reshape(b * k, *stacks.shape[2:])).reshape(b, k)
