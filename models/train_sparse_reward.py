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

from models import checkpoint
from models.data import BalancedSampler, LabelSource
from models.frames import to_tensor
from models.runtime import autocast, resolve_precision
from models.sparse_reward import LABELS, SparseRewardClassifier, SparseRewardConfig
from models.training import (
    Callback,
    Reporter,
    all_reduce_mean,
    eval_mode,
    load_train_state,
    rank_batch,
    rng_state,
    save_train_state,
    seed_everything,
    set_rng_state,
    setup_runtime,
    wrap_ddp,
)


@dataclass(frozen=True)
class SparseRewardTrainConfig:
    """Everything a sparse-classifier training run needs besides its labels."""

    model: SparseRewardConfig = field(default_factory=SparseRewardConfig)
    """Model sizes (stack length, trunk)."""
    preset: str | None = None
    """Name of the preset this came from (saved with checkpoints)."""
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
    eval_every: int = 500
    """Compute test loss and accuracy every this many steps (and at the end)."""
    log_every: int = 100
    """Report the train loss every this many steps."""
    checkpoint_every: int = 2000
    """Write a resumable checkpoint every this many steps (and at the end)."""
    amp: str = "auto"
    """Mixed precision: "auto" (bf16 where the hardware has it), "bf16" or "none"."""
    channels_last: bool = True
    """Channels-last memory format for the convolutions."""
    device: str = "auto"
    """"auto", "cpu" or "cuda"."""
    num_threads: int = 0
    """CPU intra-op threads; 0 = PyTorch's default."""
    progress: bool = True
    """Show a tqdm progress bar."""
    tensorboard: bool = True
    """Write TensorBoard event files under ``out_dir/tb``."""
    data_version: str | None = None
    """Data version saved with checkpoints; None = the labels' fingerprint."""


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
    data_version = config.data_version or train.fingerprint()
    seed_everything(config.seed)
    model = SparseRewardClassifier(config.model).to(dev).use_channels_last(config.channels_last)
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay
    )
    np_rng = np.random.default_rng([config.seed, runtime.rank])
    seed_everything(config.seed + 1_000_003 * runtime.rank)
    step = 0
    loaded = load_train_state(out_dir, runtime) if resume else None
    if loaded is not None:
        state, rng = loaded
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step = state["step"]
        if rng is not None:
            set_rng_state(rng, np_rng, {})
        else:
            np_rng = np.random.default_rng([config.seed, runtime.rank, step])
    ddp = wrap_ddp(model, runtime)
    sampler = BalancedSampler(
        train.labels, rank_batch(config.batch_size, runtime), config.class_proportions
    )
    precision = resolve_precision(config.amp, dev, setting="amp")
    reporter = Reporter(
        out_dir,
        runtime,
        config.total_steps,
        start_step=step,
        callback=callback,
        progress=config.progress,
        tensorboard=config.tensorboard,
        description="sparse reward",
    )
    metrics: dict[str, float] = {}
    running, running_n = 0.0, 0

    def save(final: bool) -> None:
        if runtime.is_main:
            checkpoint.save(
                out_dir,
                model,
                config.model,
                {"step": step, "finished": final, "metrics": metrics},
                preset=config.preset,
                data_version=data_version,
                train_config=config,
            )
        save_train_state(out_dir, runtime, step, model, optimizer, rng_state(np_rng, {}))

    try:
        while step < config.total_steps:
            idx = sampler.sample(np_rng)
            x = to_tensor(train.stacks(idx), dev)
            y = torch.as_tensor(train.labels[idx], device=dev)
            with autocast(dev, precision):
                logits = ddp(x)
            loss = F.cross_entropy(logits.float(), y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            running += float(loss.detach())
            running_n += 1
            last = step == config.total_steps
            log_now = step % config.log_every == 0 or last
            eval_now = (
                test is not None and len(test) > 0 and (step % config.eval_every == 0 or last)
            )
            if log_now or eval_now:
                now = all_reduce_mean({"losses/train": running / max(running_n, 1)}, runtime)
                running, running_n = 0.0, 0
                if eval_now:
                    now.update(evaluate(model, test, dev))
                metrics.update(now)
                reporter.report(step, now)
            if step % config.checkpoint_every == 0 or last:
                save(final=last)
        if not metrics and (out_dir / "meta.json").exists():
            metrics = checkpoint.read_meta(out_dir)["extra"].get("metrics", {})
    finally:
        reporter.close()
    return {"step": step, **metrics}
