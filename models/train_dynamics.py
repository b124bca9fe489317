"""Train the dynamics model (appendix "Dynamics model", "Loss", "Training").

Adam, lr 2e-4, batches of trajectory windows, latent overshooting with subsampling; test loss
on held-out trajectories (split by trajectory) reported next to the train loss. Callable in a
subprocess by the backend's job runner::

    from models import presets, train_dynamics
    from models.data import TrajectorySource
    train, test = TrajectorySource.from_dir("data/trajectories").split(0.1, seed=0)
    metrics = train_dynamics.train(presets.get("tiny").dynamics_train, train=train, test=test,
                                   out_dir=Path("runs/dyn"), callback=print)

``out_dir`` afterwards (and after every checkpoint) holds ``model.pt`` + ``meta.json``
(:func:`models.checkpoint.load_dynamics`), ``train_state*.pt`` (resume), ``metrics.jsonl``
and TensorBoard events under ``tb/``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from models.data import TrajectorySource
from models.dynamics import (
    DynamicsConfig,
    DynamicsModel,
    OvershootingConfig,
    overshooting_loss,
    sample_overshooting,
)
from models.frames import to_tensor
from models.runtime import autocast
from models.training import (
    Callback,
    Runtime,
    RuntimeConfig,
    TrainLoop,
    all_reduce_sum,
    eval_mode,
    rank_batch,
    seeded,
    setup_runtime,
)


@dataclass(frozen=True)
class DynamicsTrainConfig(RuntimeConfig):
    """Everything a dynamics training run needs besides its data."""

    model: DynamicsConfig = field(default_factory=DynamicsConfig)
    """Model sizes."""
    loss: OvershootingConfig = field(default_factory=OvershootingConfig)
    """Overshooting numbers (paper: 6 start points, 150 steps, 10 decoded)."""
    seed: int = 0
    """Seeds model initialisation, batch sampling and overshooting draws."""
    total_steps: int = 1_000_000
    """Optimiser steps (paper: 1M on 8 GPUs, about 2 weeks)."""
    batch_size: int = 48
    """Trajectory windows per step, over all processes (paper: 48 trajectories)."""
    sequence_length: int = 900
    """Steps per training window (paper: whole trajectories, up to 900 steps); trajectories
    shorter than this are not sampled."""
    lr: float = 2e-4
    """Adam learning rate (paper: 2e-4)."""
    grad_clip: float = 0.0
    """Clip the gradient norm to this value; 0 = off (the paper does not clip)."""
    decoder_warmup_steps: int = 200
    """Optimiser steps at the start that update only the decoder (the encoder and the
    next-state model keep their initial weights). Not in the paper; without it the latent
    collapses: while the decoder does not yet produce the mean frame, every sample's error
    points the same way, the encoder and next-state LSTMs are pushed into saturation within
    about 100 steps, their state stops depending on the observations, and the model stays a
    mean-frame predictor (measured in docs/results.md). 0 = off."""
    eval_every: int = 1000
    """Compute the test loss every this many steps (and at the end)."""
    eval_windows: int = 48
    """Held-out windows in the test loss (fixed once per run, so test points are comparable)."""
    checkpoint_every: int = 5000
    """Write a resumable checkpoint every this many steps (and at the end)."""


class _LossModule(nn.Module):
    """Wraps the model so DistributedDataParallel sees the whole loss as one forward."""

    def __init__(self, model: DynamicsModel, loss: OvershootingConfig) -> None:
        super().__init__()
        self.model = model
        self.loss = loss

    def forward(self, frames, actions, starts, offsets) -> torch.Tensor:
        return overshooting_loss(
            self.model,
            frames,
            actions,
            starts,
            offsets,
            self.loss.predictions_length,
            self.loss.rarity_weight,
        )


def hold_latent_models(model: DynamicsModel) -> None:
    """Drop the gradients of the encoder and the next-state model, so that this step changes
    only how latents are drawn: the decoder and the frame skip path's warp (Adam skips
    parameters without a gradient, its moments and step count included). Gradients are
    dropped after the backward pass, so DistributedDataParallel still reduces every parameter
    as usual."""
    for name, param in model.named_parameters():
        if not name.startswith(("decoder.", "warp.")):
            param.grad = None


def _test_set(
    config: DynamicsTrainConfig, test: TrajectorySource, runtime: Runtime
) -> list[tuple[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor]]:
    """Fixed held-out windows and overshooting draws, split over ranks, in batches."""
    rng = np.random.default_rng([config.seed, 7919])
    gen = torch.Generator().manual_seed(config.seed + 7919)
    frames, actions = test.sample_windows(config.eval_windows, config.sequence_length, rng)
    starts, offsets = sample_overshooting(
        config.eval_windows, config.sequence_length, config.loss, gen
    )
    mine = np.arange(runtime.rank, config.eval_windows, runtime.world_size)
    step = max(1, config.batch_size // runtime.world_size)
    return [
        (frames[i], actions[i], starts[i], offsets[i])
        for i in (mine[j : j + step] for j in range(0, len(mine), step))
    ]


def mean_frame(source: TrajectorySource, seed: int, frames: int = 2048) -> np.ndarray:
    """The mean of ``frames`` frames drawn uniformly from ``source`` (float (72, 96, 3) in
    [0, 1]): the best prediction that ignores the observations."""
    sampled, _ = source.sample_windows(frames, 0, np.random.default_rng([seed, 104729]))
    return sampled[:, 0].mean(axis=0, dtype=np.float64).astype(np.float32) / 255.0


def mean_frame_loss(mean: np.ndarray, batches: list, runtime: Runtime | None = None) -> float:
    """The overshooting loss of always predicting ``mean`` on the fixed test windows (of all
    processes under torchrun): the level a model that has learnt nothing from its
    observations sits at (a collapsed latent gives a test loss at or above it)."""
    total = torch.zeros(2, dtype=torch.float64)
    for frames, _, starts, offsets in batches:
        targets = (starts[:, :, None] + offsets).reshape(len(frames), -1).numpy()
        picked = np.take_along_axis(frames, targets[:, :, None, None, None], axis=1)
        err = picked.astype(np.float32) / 255.0 - mean
        total += torch.tensor([float(np.square(err).sum()), targets.size], dtype=torch.float64)
    if runtime is not None:
        total = all_reduce_sum(total.to(runtime.device), runtime).cpu()
    return float(total[0] / total[1].clamp(min=1))


def evaluate(
    model: DynamicsModel,
    batches: list,
    config: DynamicsTrainConfig,
    runtime: Runtime,
    precision: str,
) -> float:
    """Mean overshooting loss over the fixed test windows (all ranks together)."""
    dev = runtime.device
    total = torch.zeros(2, dtype=torch.float64, device=dev)
    with eval_mode(model), autocast(dev, precision):
        for frames, actions, starts, offsets in batches:
            loss = overshooting_loss(
                model,
                to_tensor(frames, dev),
                torch.as_tensor(actions, device=dev),
                starts.to(dev),
                offsets.to(dev),
                config.loss.predictions_length,
                config.loss.rarity_weight,
            )
            total[0] += float(loss) * len(frames)
            total[1] += len(frames)
    total = all_reduce_sum(total, runtime)
    return float(total[0] / total[1].clamp(min=1))


def train(
    config: DynamicsTrainConfig,
    *,
    train: TrajectorySource,
    test: TrajectorySource | None = None,
    out_dir: Path | str,
    callback: Callback | None = None,
    resume: bool = True,
) -> dict[str, Any]:
    """Train (or continue training) a dynamics model into ``out_dir``; returns final metrics
    (``losses/train``, ``losses/test`` if a test source was given, ``step``)."""
    out_dir = Path(out_dir)
    runtime = setup_runtime(config.device, config.num_threads)
    dev = runtime.device
    with seeded(config.seed, runtime):  # same initial weights on every rank
        model = DynamicsModel(config.model).to(dev)
        if config.channels_last:
            model.use_channels_last()
        optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    loop = TrainLoop(
        config,
        runtime=runtime,
        out_dir=out_dir,
        model=model,
        optimizer=optimizer,
        seed=config.seed,
        data_version=config.data_version or train.fingerprint(),
        resume=resume,
        generator_seeds={"overshooting": lambda step: config.seed * 1000 + runtime.rank + 7 * step},
        train_module=_LossModule(model, config.loss),
        callback=callback,
        description="dynamics",
    )
    gen = loop.rng.torch["overshooting"]
    local_batch = rank_batch(config.batch_size, runtime)
    test_batches = _test_set(config, test, runtime) if test is not None and len(test) else None
    if test_batches is not None:
        # What predicting the mean frame scores on the same windows: a test loss that stays
        # at this level means the model learnt nothing from its observations.
        loop.metrics["losses/test_mean_frame"] = mean_frame_loss(
            mean_frame(train, config.seed), test_batches, runtime
        )
    throughput = {"frames": 0, "since": time.perf_counter()}

    def train_step() -> torch.Tensor:
        frames_np, actions_np = train.sample_windows(
            local_batch, config.sequence_length, loop.rng.numpy
        )
        starts, offsets = sample_overshooting(
            local_batch, config.sequence_length, config.loss, gen, dev
        )
        frames = to_tensor(frames_np, dev)
        actions = torch.as_tensor(actions_np, device=dev)
        with loop.autocast():
            loss = loop.ddp(frames, actions, starts, offsets)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if loop.step < config.decoder_warmup_steps:
            hold_latent_models(model)
        if config.grad_clip > 0:
            nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        throughput["frames"] += frames.shape[0] * frames.shape[1] * runtime.world_size
        return loss

    def frames_per_second() -> dict[str, float]:
        dt = time.perf_counter() - throughput["since"]
        fps = throughput["frames"] / dt if dt > 0 else 0.0
        throughput.update(frames=0, since=time.perf_counter())
        return {"charts/frames_per_second": fps}

    def test_loss() -> dict[str, float]:
        return {"losses/test": evaluate(model, test_batches, config, runtime, loop.precision)}

    metrics = loop.run(
        train_step,
        evaluate=test_loss if test_batches is not None else None,
        evaluate_first=True,
        log_extras=frames_per_second,
    )
    return {"step": loop.step, **metrics}
