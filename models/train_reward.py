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
from models.runtime import autocast, resolve_precision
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
class RewardTrainConfig:
    """Everything a reward-ensemble training run needs besides its sketches."""

    model: RewardConfig = field(default_factory=RewardConfig)
    """Model sizes."""
    preset: str | None = None
    """Name of the preset this came from (saved with checkpoints)."""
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
    eval_every: int = 500
    """Compute the test losses every this many steps (and at the end)."""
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
    """Write TensorBoard event files under each member's ``tb/``."""
    data_version: str | None = None
    """Data version saved with checkpoints; None = the sketches' fingerprint."""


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
    runtime,
    data_version: str,
) -> dict[str, float]:
    dev = runtime.device
    seed = config.seed + member
    if resume and (out_dir / "meta.json").exists():
        meta = checkpoint.read_meta(out_dir)
        if meta["extra"].get("finished") and meta["extra"].get("step") == config.total_steps:
            return meta["extra"].get("metrics", {})
    seed_everything(seed)
    model = RewardModel(config.model).to(dev).use_channels_last(config.channels_last)
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay
    )
    np_rng = np.random.default_rng([seed, runtime.rank])
    seed_everything(seed + 1_000_003 * runtime.rank)  # dropout masks differ per rank
    ema = WeightAverage(model, config.ema_decay) if config.ema_decay else None
    step = 0
    loaded = load_train_state(out_dir, runtime) if resume else None
    if loaded is not None:
        state, rng = loaded
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step = state["step"]
        if ema is not None:
            ema.load(state["extra"].get("ema"), model)
        if rng is not None:
            set_rng_state(rng, np_rng, {})
        else:
            np_rng = np.random.default_rng([seed, runtime.rank, step])
    ddp = wrap_ddp(model, runtime)
    sampler = BalancedSampler(
        train.groups, rank_batch(config.batch_size, runtime), config.group_proportions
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
        tag={"member": member, "num_members": config.num_seeds},
        description=f"reward {member + 1}/{config.num_seeds}",
    )
    metrics: dict[str, float] = {}
    running, running_n = 0.0, 0

    def save(final: bool) -> None:
        if runtime.is_main:
            checkpoint.save(
                out_dir,
                model if ema is None else ema.module,
                config.model,
                {
                    "step": step,
                    "finished": final,
                    "metrics": metrics,
                    "seed": seed,
                    "member": member,
                },
                preset=config.preset,
                data_version=data_version,
                train_config=config,
            )
        extra = {"ema": ema.module.state_dict()} if ema is not None else None
        save_train_state(
            out_dir, runtime, step, model, optimizer, rng_state(np_rng, {}), extra=extra
        )

    try:
        while step < config.total_steps:
            idx = sampler.sample(np_rng)
            x = to_tensor(train.frames[idx], dev)
            y = torch.as_tensor(train.values[idx], device=dev)
            with autocast(dev, precision):
                pred = ddp(x)
            loss = F.mse_loss(pred.float(), y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if ema is not None:
                ema.update(model)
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
                    now.update(group_losses(model if ema is None else ema.module, test, dev))
                metrics.update(now)
                reporter.report(step, now)
            if step % config.checkpoint_every == 0 or last:
                save(final=last)
    finally:
        reporter.close()
    return metrics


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
