"""Train reward models on sketches (appendix "Reward model"): an ensemble of seeds.

MSE to sketched values, AdamW (weight decay 2e-4, lr 8e-4, betas (0.7, 0.9)), batches of 64
drawn 0.4 / 0.3 / 0.3 from the close-to-apple / close-to-hazard / neither groups
(:class:`models.data.BalancedSampler`), 20,000 batches at paper scale. The test split is made
within each group; the test loss is reported per group and as the mean of the groups
(``losses/test``), so rare situations count as much as common ones.

``out_dir`` afterwards holds ``ensemble.json`` and ``member_<i>/`` (one reward model directory
per seed, each resumable); load with :func:`models.checkpoint.load_reward_ensemble`.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from models import checkpoint
from models.data import GROUP_PROPORTIONS, GROUPS, BalancedSampler, SketchSource
from models.frames import to_tensor
from models.reward import RewardConfig, RewardModel
from models.training import (
    Callback,
    Runtime,
    RuntimeConfig,
    TrainLoop,
    eval_mode,
    rank_batch,
    seeded,
    setup_runtime,
)


@dataclass(frozen=True)
class RewardTrainConfig(RuntimeConfig):
    """Everything a reward-ensemble training run needs besides its sketches."""

    model: RewardConfig = field(default_factory=RewardConfig)
    """Model sizes."""
    seed: int = 0
    """Seed of member 0; member i uses seed + i."""
    num_seeds: int = 3
    """Ensemble members, each trained with its own seed on the same sketches (paper: 3)."""
    total_steps: int = 20_000
    """Batches per member (paper: 20,000)."""
    batch_size: int = 64
    """Sketched timesteps per batch, over all processes (paper: 64)."""
    group_proportions: tuple[float, float, float] = GROUP_PROPORTIONS
    """Batch shares of apple / hazard / neither (paper: 0.4 / 0.3 / 0.3)."""
    lr: float = 8e-4
    """AdamW learning rate (paper: 8e-4)."""
    weight_decay: float = 2e-4
    """AdamW weight decay (paper: 2e-4)."""
    betas: tuple[float, float] = (0.7, 0.9)
    """AdamW betas (paper: 0.7, 0.9)."""
    test_fraction: float = 0.1
    """Share of each group held out when ``train`` is called without a test source."""
    ema_decay: float = 0.0
    """Evaluate and save an exponential moving average of the weights, updated after every
    batch with this decay (e.g. 0.98: about the last 50 batches); 0 = off, the last iterate
    as in the paper. At a constant learning rate the last iterate's test loss per group
    moves several-fold from one evaluation to the next (docs/results.md)."""


def group_losses(
    model: torch.nn.Module, sketches: SketchSource, device: torch.device, batch: int = 256
) -> dict[str, float]:
    """Test MSE per group (``losses/test_apple`` ...) and their mean (``losses/test``)."""
    sq = predict_values(model, sketches, device, batch) - sketches.values
    sq = sq**2
    out: dict[str, float] = {}
    for g, name in enumerate(GROUPS):
        sel = sketches.groups == g
        if sel.any():
            out[f"losses/test_{name}"] = float(sq[sel].mean())
    if out:
        out["losses/test"] = float(np.mean(list(out.values())))
    return out


def predict_values(
    model: torch.nn.Module, sketches: SketchSource, device: torch.device, batch: int = 256
) -> np.ndarray:
    """Predicted values (N,) of all sketched frames, in eval mode."""
    preds = []
    with eval_mode(model):
        for i in range(0, len(sketches), batch):
            x = to_tensor(sketches.frames[i : i + batch], device)
            preds.append(model(x).float().cpu().numpy())
    return np.concatenate(preds) if preds else np.zeros(0, np.float32)


class WeightAverage:
    """An exponential moving average of a model's weights (a copy of the model)."""

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        self.module = copy.deepcopy(model)
        self.module.requires_grad_(False)
        self.decay = decay

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """average <- decay * average + (1 - decay) * weights."""
        averaged = list(self.module.parameters())
        torch._foreach_lerp_(averaged, list(model.parameters()), 1.0 - self.decay)

    def load(self, state: dict | None, model: torch.nn.Module) -> None:
        """The saved average, or (a state from before averaging was on) the weights."""
        self.module.load_state_dict(state if state is not None else model.state_dict())


def _train_member(
    config: RewardTrainConfig,
    member: int,
    train: SketchSource,
    test: SketchSource | None,
    out_dir: Path,
    callback: Callback | None,
    resume: bool,
    runtime: Runtime,
    data_version: str,
) -> dict[str, float]:
    """Train (or continue, or skip when finished) ensemble member ``member`` into
    ``out_dir``; returns its final metrics."""
    dev = runtime.device
    seed = config.seed + member
    if resume and (out_dir / "meta.json").exists():
        meta = checkpoint.read_meta(out_dir)
        if meta["extra"].get("finished") and meta["extra"].get("step") == config.total_steps:
            return meta["extra"].get("metrics", {})
    with seeded(seed, runtime):  # dropout masks differ per rank after the block
        model = RewardModel(config.model).to(dev).use_channels_last(config.channels_last)
        optimizer = torch.optim.AdamW(
            model.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay
        )
    ema = WeightAverage(model, config.ema_decay) if config.ema_decay else None
    loop = TrainLoop(
        config,
        runtime=runtime,
        out_dir=out_dir,
        model=model,
        optimizer=optimizer,
        seed=seed,
        data_version=data_version,
        resume=resume,
        saved_model=None if ema is None else ema.module,
        meta={"seed": seed, "member": member},
        state_extra=None if ema is None else lambda: {"ema": ema.module.state_dict()},
        callback=callback,
        tag={"member": member, "num_members": config.num_seeds},
        description=f"reward {member + 1}/{config.num_seeds}",
    )
    if ema is not None and loop.resumed_extra is not None:
        ema.load(loop.resumed_extra.get("ema"), model)
    sampler = BalancedSampler(
        train.groups, rank_batch(config.batch_size, runtime), config.group_proportions
    )

    def train_step() -> torch.Tensor:
        idx = sampler.sample(loop.rng.numpy)
        x = to_tensor(train.frames[idx], dev)
        y = torch.as_tensor(train.values[idx], device=dev)
        with loop.autocast():
            pred = loop.ddp(x)
        loss = F.mse_loss(pred.float(), y)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if ema is not None:
            ema.update(model)
        return loss

    def test_metrics() -> dict[str, float]:
        return group_losses(loop.saved_model, test, dev)

    has_test = test is not None and len(test) > 0
    return loop.run(train_step, evaluate=test_metrics if has_test else None)


def train(
    config: RewardTrainConfig,
    *,
    train: SketchSource,
    test: SketchSource | None = None,
    out_dir: Path | str,
    callback: Callback | None = None,
    resume: bool = True,
) -> dict[str, Any]:
    """Train ``config.num_seeds`` reward models into ``out_dir/member_<i>`` and write
    ``ensemble.json``. Without ``test``, ``train`` is split within groups by
    ``config.test_fraction``. Returns the mean over members of each final metric, plus
    ``members`` (each member's metrics)."""
    if not 0.0 <= config.ema_decay < 1.0:  # before anything is set up or written
        raise ValueError(f"ema_decay must be in [0, 1), got {config.ema_decay}")
    out_dir = Path(out_dir)
    if test is None and config.test_fraction > 0:
        train, test = train.split(config.test_fraction, config.seed)
    runtime = setup_runtime(config.device, config.num_threads)
    data_version = config.data_version or train.fingerprint()
    names = [f"member_{i}" for i in range(config.num_seeds)]
    per_member = [
        _train_member(
            config, i, train, test, out_dir / name, callback, resume, runtime, data_version
        )
        for i, name in enumerate(names)
    ]
    keys = sorted(set().union(*per_member)) if per_member else []
    summary = {k: float(np.mean([m[k] for m in per_member if k in m])) for k in keys}
    if runtime.is_main:
        checkpoint.save_ensemble_index(
            out_dir,
            names,
            {"metrics": summary, "members": per_member},
            preset=config.preset,
            data_version=data_version,
        )
    return {**summary, "members": per_member}
