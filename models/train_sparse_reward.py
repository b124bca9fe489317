"""Train the sparse-feedback classifier (paper baseline "ReQueST using sparse feedback").

Cross-entropy over good / unsafe / neutral on stacks of 5 frames, the reward model's optimiser
(AdamW, lr 8e-4, betas (0.7, 0.9), weight decay 2e-4) and balanced batches by label (the
paper gives no numbers for this baseline; we reuse the sketch groups' 0.4 / 0.3 / 0.3 with
good in the apple role). ``out_dir`` holds one model directory
(:func:`models.checkpoint.load_sparse_reward`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from models.data import BalancedSampler, LabelSource
from models.frames import to_tensor
from models.sparse_reward import LABELS, SparseRewardClassifier, SparseRewardConfig
from models.training import (
    Callback,
    RuntimeConfig,
    TrainLoop,
    eval_mode,
    rank_batch,
    seeded,
    setup_runtime,
)


@dataclass(frozen=True)
class SparseRewardTrainConfig(RuntimeConfig):
    """Everything a sparse-classifier training run needs besides its labels."""

    model: SparseRewardConfig = field(default_factory=SparseRewardConfig)
    """Model sizes (stack length, trunk)."""
    seed: int = 0
    """Seeds initialisation and batch sampling."""
    total_steps: int = 20_000
    """Batches."""
    batch_size: int = 64
    """Stacks per batch, over all processes."""
    class_proportions: tuple[float, float, float] = (0.4, 0.3, 0.3)
    """Batch shares of good / unsafe / neutral."""
    lr: float = 8e-4
    """AdamW learning rate."""
    weight_decay: float = 2e-4
    """AdamW weight decay."""
    betas: tuple[float, float] = (0.7, 0.9)
    """AdamW betas."""
    test_fraction: float = 0.1
    """Share of each label held out when ``train`` is called without a test source."""


def evaluate(
    model: SparseRewardClassifier, labels: LabelSource, device: torch.device, batch: int = 128
) -> dict[str, float]:
    """Test cross-entropy (mean over labels present), accuracy, per-label accuracy."""
    logits = []
    with eval_mode(model):
        for i in range(0, len(labels), batch):
            idx = np.arange(i, min(i + batch, len(labels)))
            logits.append(model(to_tensor(labels.stacks(idx), device)).float().cpu())
    logits_t = torch.cat(logits)
    y = torch.as_tensor(labels.labels)
    ce = F.cross_entropy(logits_t, y, reduction="none")
    correct = (logits_t.argmax(-1) == y).float()
    out: dict[str, float] = {}
    per_label = []
    for k, name in enumerate(LABELS):
        sel = y == k
        if sel.any():
            per_label.append(float(ce[sel].mean()))
            out[f"charts/test_accuracy_{name}"] = float(correct[sel].mean())
    out["losses/test"] = float(np.mean(per_label))
    out["charts/test_accuracy"] = float(correct.mean())
    return out


def train(
    config: SparseRewardTrainConfig,
    *,
    train: LabelSource,
    test: LabelSource | None = None,
    out_dir: Path | str,
    callback: Callback | None = None,
    resume: bool = True,
) -> dict[str, Any]:
    """Train the classifier into ``out_dir``; returns final metrics."""
    out_dir = Path(out_dir)
    if train.stack != config.model.stack:
        raise ValueError(
            f"labels are stacked {train.stack} frames deep but the model takes "
            f"{config.model.stack}; build the LabelSource with stack={config.model.stack}"
        )
    if test is None and config.test_fraction > 0:
        train, test = train.split(config.test_fraction, config.seed)
    runtime = setup_runtime(config.device, config.num_threads)
    dev = runtime.device
    with seeded(config.seed, runtime):
        model = SparseRewardClassifier(config.model).to(dev)
        model.use_channels_last(config.channels_last)
        optimizer = torch.optim.AdamW(
            model.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay
        )
    loop = TrainLoop(
        config,
        runtime=runtime,
        out_dir=out_dir,
        model=model,
        optimizer=optimizer,
        seed=config.seed,
        data_version=config.data_version or train.fingerprint(),
        resume=resume,
        callback=callback,
        description="sparse reward",
    )
    sampler = BalancedSampler(
        train.labels, rank_batch(config.batch_size, runtime), config.class_proportions
    )

    def train_step() -> torch.Tensor:
        idx = sampler.sample(loop.rng.numpy)
        x = to_tensor(train.stacks(idx), dev)
        y = torch.as_tensor(train.labels[idx], device=dev)
        with loop.autocast():
            logits = loop.ddp(x)
        loss = F.cross_entropy(logits.float(), y)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss

    def test_metrics() -> dict[str, float]:
        return evaluate(model, test, dev)

    has_test = test is not None and len(test) > 0
    metrics = loop.run(train_step, evaluate=test_metrics if has_test else None)
    return {"step": loop.step, **metrics}
