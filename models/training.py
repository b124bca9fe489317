"""The training jobs' one loop and its plumbing: the runtime settings every trainer's config
shares (:class:`RuntimeConfig`), torchrun/DDP, seeding, checkpoint + resume with RNG state,
progress reporting (callback, tqdm, TensorBoard, ``metrics.jsonl``) and :class:`TrainLoop`,
the one place that resumes, keeps the log / eval / checkpoint cadence and saves. Each trainer
(``train_dynamics``, ``train_reward``, ``train_sparse_reward``) stays one readable file: its
config, its model and optimiser, one training step and its evaluation.

A job runs unchanged as a single CPU process, on one GPU, and under ``torchrun`` (one process
per device, DistributedDataParallel, gloo on CPU / NCCL on GPU). Rank 0 writes checkpoints and
logs; every rank saves its own RNG state so a resumed run draws the same batches again.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from models import checkpoint
from models.checkpoint import atomic_torch_save
from models.runtime import autocast, autocast_dtype, resolve_precision

Callback = Callable[[dict[str, Any]], None]
"""Receives ``{"step": int, "total_steps": int, "metrics": {"losses/train": ..., ...}}``."""

RANK_SEED_STRIDE = 1_000_003
"""After the shared initialisation rank r seeds the global generators with seed + r * this."""


@dataclass(frozen=True)
class RuntimeConfig:
    """How a training run runs, reports and records itself: the settings every trainer's
    config shares, by inheritance. (A base class rather than a nested ``runtime`` field: the
    fields keep their flat names in job overrides, ``--set``, ``--amp`` and the
    ``train_config`` of every checkpoint's ``meta.json``, old and new.)"""

    preset: str | None = None
    """Name of the preset this came from (saved with checkpoints)."""
    eval_every: int = 500
    """Evaluate on the test data every this many steps (and at the end)."""
    log_every: int = 100
    """Report the train loss every this many steps."""
    checkpoint_every: int = 2000
    """Write a resumable checkpoint every this many steps (and at the end)."""
    amp: str = "auto"
    """Mixed precision, in :data:`models.runtime.PRECISIONS`: "auto" (bf16 where the hardware
    has it), "bfloat16" or "float32" (also spelt "bf16" and "none")."""
    channels_last: bool = True
    """Channels-last memory format for the convolutions."""
    device: str = "auto"
    """"auto", "cpu" or "cuda"; under torchrun each process takes its LOCAL_RANK GPU."""
    num_threads: int = 0
    """CPU intra-op threads; 0 = PyTorch's default."""
    progress: bool = True
    """Show a tqdm progress bar."""
    tensorboard: bool = True
    """Write TensorBoard event files under the run's (each ensemble member's) ``tb/``."""
    data_version: str | None = None
    """Data version saved with checkpoints; None = the training data's fingerprint."""


@dataclass
class Runtime:
    """Where this process runs."""

    device: torch.device
    """Device of this process."""
    rank: int = 0
    """Global rank (0 without torchrun)."""
    world_size: int = 1
    """Number of processes."""

    @property
    def is_main(self) -> bool:
        """Whether this process logs and writes checkpoints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """Whether gradients are averaged across processes."""
        return self.world_size > 1


def setup_runtime(device: str = "auto", num_threads: int = 0) -> Runtime:
    """Pick the device, join the torchrun process group if launched by torchrun.

    ``device``: "auto" (CUDA if available, else CPU), "cpu", "cuda". ``num_threads``: intra-op
    CPU threads, 0 to leave PyTorch's default.
    """
    if num_threads > 0:
        torch.set_num_threads(num_threads)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if use_cuda:
        torch.cuda.set_device(local)
        dev = torch.device("cuda", local)
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
        torch.backends.cudnn.benchmark = True
    else:
        dev = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return Runtime(dev, rank, world)


def resolve_amp(amp: str, device: torch.device) -> torch.dtype | None:
    """Autocast dtype of a training config's ``amp`` on ``device`` (None = float32); the
    names are :data:`models.runtime.PRECISIONS` or their aliases ``bf16`` / ``none``."""
    return autocast_dtype(resolve_precision(amp, device, setting="amp"))


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and PyTorch's global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@contextlib.contextmanager
def seeded(seed: int, runtime: Runtime) -> Iterator[None]:
    """Seed the global generators with ``seed`` for the block, then with this rank's own seed.

    Build the model and optimiser in the block: every rank starts from the same weights, and
    afterwards each rank draws its own dropout masks.
    """
    seed_everything(seed)
    yield
    seed_everything(seed + RANK_SEED_STRIDE * runtime.rank)


def wrap_ddp(module: nn.Module, runtime: Runtime) -> nn.Module:
    """``module`` wrapped in DistributedDataParallel under torchrun, as is otherwise."""
    if not runtime.distributed:
        return module
    ids = [runtime.device.index] if runtime.device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(module, device_ids=ids)


def all_reduce_mean(values: dict[str, float], runtime: Runtime) -> dict[str, float]:
    """Average scalars across processes (identity without torchrun)."""
    if not runtime.distributed or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=runtime.device)
    dist.all_reduce(t)
    return {k: float(v) / runtime.world_size for k, v in zip(keys, t.tolist(), strict=True)}


def all_reduce_sum(t: torch.Tensor, runtime: Runtime) -> torch.Tensor:
    """Sum a tensor across processes (identity without torchrun)."""
    if runtime.distributed:
        dist.all_reduce(t)
    return t


def barrier(runtime: Runtime) -> None:
    """Wait for every process."""
    if runtime.distributed:
        dist.barrier()


def rank_batch(batch_size: int, runtime: Runtime) -> int:
    """This process's share of a global batch."""
    if batch_size % runtime.world_size:
        raise ValueError(
            f"batch_size={batch_size} does not split over {runtime.world_size} processes; "
            f"use a multiple of the number of processes"
        )
    return batch_size // runtime.world_size


# -- RNG state ------------------------------------------------------------------------------


def rng_state(np_rng: np.random.Generator, generators: dict[str, torch.Generator]) -> dict:
    """Everything random that a training step draws from."""
    state = {
        "numpy": np_rng.bit_generator.state,
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
        "generators": {k: g.get_state() for k, g in generators.items()},
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(
    state: dict, np_rng: np.random.Generator, generators: dict[str, torch.Generator]
) -> None:
    """Restore :func:`rng_state`."""
    np_rng.bit_generator.state = state["numpy"]
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    for k, g in generators.items():
        g.set_state(state["generators"][k])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class RunRandomness:
    """What a training step draws from on this rank: a NumPy generator (``numpy``) and named
    torch generators (``torch``), seeded from the run's seed and the rank.

    ``generator_seeds`` maps each torch generator's name to its seed at a step (step 0 at the
    start, the resumed step when a rank's saved RNG state is from another step).
    """

    def __init__(
        self,
        seed: int,
        runtime: Runtime,
        generator_seeds: Mapping[str, Callable[[int], int]] | None = None,
    ) -> None:
        self.seed = seed
        self.rank = runtime.rank
        self.generator_seeds = dict(generator_seeds or {})
        self.numpy = np.random.default_rng([seed, self.rank])
        self.torch = {
            name: torch.Generator().manual_seed(at(0)) for name, at in self.generator_seeds.items()
        }

    def state(self) -> dict:
        """:func:`rng_state` of these generators and the global ones."""
        return rng_state(self.numpy, self.torch)

    def restore(self, state: dict | None, step: int) -> None:
        """Continue from a saved :meth:`state`, or (None: this rank's RNG file is from another
        step) reseed deterministically from ``step``."""
        if state is not None:
            set_rng_state(state, self.numpy, self.torch)
            return
        self.numpy = np.random.default_rng([self.seed, self.rank, step])
        for name, gen in self.torch.items():
            gen.manual_seed(self.generator_seeds[name](step))


# -- checkpoint / resume --------------------------------------------------------------------


def train_state_paths(out_dir: Path, runtime: Runtime) -> tuple[Path, Path]:
    """(shared state written by rank 0, this rank's RNG file)."""
    return out_dir / "train_state.pt", out_dir / f"train_state_rank{runtime.rank}.pt"


def save_train_state(
    out_dir: Path,
    runtime: Runtime,
    step: int,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    rng: dict,
    extra: dict | None = None,
) -> None:
    """Model + optimiser + step (rank 0) and per-rank RNG state, each in one atomic file."""
    shared, mine = train_state_paths(out_dir, runtime)
    # The checksum lets anyone check that the processes hold the same (synchronised) weights.
    checksum = float(sum(p.detach().double().sum() for p in model.parameters()))
    atomic_torch_save({"step": step, "rng": rng, "param_checksum": checksum}, mine)
    if runtime.is_main:
        module = getattr(model, "module", model)
        atomic_torch_save(
            {
                "step": step,
                "model": module.state_dict(),
                "optimizer": optimizer.state_dict(),
                "rng": rng,
                "extra": extra or {},
            },
            shared,
        )
    barrier(runtime)


def load_train_state(out_dir: Path, runtime: Runtime) -> tuple[dict, dict | None] | None:
    """(shared state, this rank's RNG state or None if it is from another step), or None."""
    shared, mine = train_state_paths(out_dir, runtime)
    if not shared.exists():
        return None
    state = torch.load(shared, map_location="cpu", weights_only=False)
    rng = state["rng"] if runtime.is_main else None
    if not runtime.is_main and mine.exists():
        own = torch.load(mine, map_location="cpu", weights_only=False)
        rng = own["rng"] if own["step"] == state["step"] else None
    return state, rng


# -- progress ------------------------------------------------------------------------------


class Reporter:
    """Sends metrics to the callback, TensorBoard, ``metrics.jsonl`` and a tqdm bar (rank 0).

    On resume from step k, TensorBoard events and ``metrics.jsonl`` lines after k are dropped so
    the curve continues where the checkpoint left it.
    """

    def __init__(
        self,
        out_dir: Path,
        runtime: Runtime,
        total_steps: int,
        *,
        start_step: int = 0,
        callback: Callback | None = None,
        progress: bool = True,
        tensorboard: bool = True,
        tag: dict[str, Any] | None = None,
        description: str = "train",
    ) -> None:
        self.runtime = runtime
        self.total = total_steps
        self.callback = callback if runtime.is_main else None
        self.tag = tag or {}
        self.writer = None
        self.bar = None
        self.jsonl = out_dir / "metrics.jsonl"
        self._t0 = time.perf_counter()
        self._step0 = start_step
        if not runtime.is_main:
            return
        out_dir.mkdir(parents=True, exist_ok=True)
        if self.jsonl.exists():
            kept = [
                line
                for line in self.jsonl.read_text().splitlines()
                if line.strip() and json.loads(line)["step"] <= start_step
            ]
            self.jsonl.write_text("".join(line + "\n" for line in kept))
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(out_dir / "tb"), purge_step=start_step + 1)
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(
                total=total_steps, initial=start_step, desc=description, dynamic_ncols=True
            )

    def steps_per_second(self, step: int) -> float:
        """Training speed since this reporter started."""
        dt = time.perf_counter() - self._t0
        return (step - self._step0) / dt if dt > 0 else 0.0

    def report(self, step: int, metrics: dict[str, float]) -> None:
        """Record metrics at ``step`` (rank 0 only; other ranks return)."""
        if not self.runtime.is_main:
            return
        if self.writer is not None:
            for k, v in metrics.items():
                self.writer.add_scalar(k, v, step)
        with open(self.jsonl, "a") as f:
            f.write(json.dumps({"step": step, **self.tag, "metrics": metrics}) + "\n")
        if self.bar is not None:
            self.bar.n = step
            shown = {
                k.split("/")[-1]: f"{v:.4g}" for k, v in metrics.items() if k.startswith("losses/")
            }
            self.bar.set_postfix(shown, refresh=True)
        if self.callback is not None:
            self.callback({"step": step, "total_steps": self.total, **self.tag, "metrics": metrics})

    def close(self) -> None:
        """Flush and close outputs."""
        if self.writer is not None:
            self.writer.close()
        if self.bar is not None:
            self.bar.close()


# -- the loop ------------------------------------------------------------------------------


@dataclass(eq=False)
class TrainLoop:
    """The one training loop: resume, DistributedDataParallel, the running train loss, the log /
    eval / checkpoint cadence, the checkpoint files and the reports.

    A trainer builds its model and optimiser inside :func:`seeded`, makes the loop (which
    resumes from ``out_dir`` when it holds a train state and ``resume`` is set) and calls
    :meth:`run` with its training step. Checkpoints go to ``out_dir``: ``model.pt`` +
    ``meta.json`` (rank 0; :func:`models.checkpoint.save` of ``saved_model`` with ``extra``
    ``{"step", "finished", "metrics", **meta}``) and ``train_state*.pt`` (model, optimiser,
    step, every rank's RNG state and ``state_extra()``; :func:`save_train_state`).
    """

    config: RuntimeConfig
    """The trainer's config; also read: ``model`` (saved as the model config), ``total_steps``."""
    runtime: Runtime
    """Where this process runs."""
    out_dir: Path
    """Checkpoints, ``metrics.jsonl`` and ``tb/``."""
    model: nn.Module
    """The model trained (and resumed)."""
    optimizer: torch.optim.Optimizer
    """Its optimiser (resumed too)."""
    seed: int
    """Seed of this run's generators (:class:`RunRandomness`)."""
    data_version: str
    """Data version saved with checkpoints."""
    resume: bool = True
    """Continue from ``out_dir``'s train state when there is one."""
    generator_seeds: Mapping[str, Callable[[int], int]] | None = None
    """Torch generators the training step draws from, by name (:class:`RunRandomness`)."""
    train_module: nn.Module | None = None
    """What DistributedDataParallel wraps and :attr:`ddp` calls (None: ``model``)."""
    saved_model: nn.Module | None = None
    """What checkpoints hold (None: ``model``; e.g. a weight average)."""
    meta: dict[str, Any] = field(default_factory=dict)
    """More entries of the checkpoints' ``extra``."""
    state_extra: Callable[[], dict | None] | None = None
    """More state for the train state files (e.g. a weight average)."""
    callback: Callback | None = None
    """Receives every report (rank 0)."""
    tag: dict[str, Any] | None = None
    """Goes into every report (e.g. the ensemble member)."""
    description: str = "train"
    """The progress bar's label."""

    def __post_init__(self) -> None:
        self.rng = RunRandomness(self.seed, self.runtime, self.generator_seeds)
        self.step = 0
        """Optimiser steps taken (a training step reads it before the loop counts it)."""
        self.resumed_extra: dict | None = None
        """The resumed train state's ``extra`` (None when starting afresh)."""
        loaded = load_train_state(self.out_dir, self.runtime) if self.resume else None
        if loaded is not None:
            state, rng = loaded
            self.model.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.step = state["step"]
            self.resumed_extra = state.get("extra", {})
            self.rng.restore(rng, self.step)
        trained = self.model if self.train_module is None else self.train_module
        self.ddp = wrap_ddp(trained, self.runtime)
        self.precision = resolve_precision(self.config.amp, self.runtime.device, setting="amp")
        if self.saved_model is None:
            self.saved_model = self.model
        self.metrics: dict[str, float] = {}
        """The latest value of every metric reported (what checkpoints and :meth:`run` give)."""

    def autocast(self) -> contextlib.AbstractContextManager:
        """Mixed precision of ``config.amp`` on this process's device."""
        return autocast(self.runtime.device, self.precision)

    def save(self, final: bool) -> None:
        """Write a checkpoint of the current step (every rank takes part)."""
        if self.runtime.is_main:
            checkpoint.save(
                self.out_dir,
                self.saved_model,
                self.config.model,
                {"step": self.step, "finished": final, "metrics": self.metrics, **self.meta},
                preset=self.config.preset,
                data_version=self.data_version,
                train_config=self.config,
            )
        extra = self.state_extra() if self.state_extra is not None else None
        save_train_state(
            self.out_dir,
            self.runtime,
            self.step,
            self.model,
            self.optimizer,
            self.rng.state(),
            extra=extra,
        )

    def run(
        self,
        train_step: Callable[[], torch.Tensor],
        *,
        evaluate: Callable[[], dict[str, float]] | None = None,
        evaluate_first: bool = False,
        log_extras: Callable[[], dict[str, float]] | None = None,
    ) -> dict[str, float]:
        """Train until ``total_steps``; returns :attr:`metrics`.

        ``train_step()``: one optimiser step, returning its loss. ``evaluate()``: test metrics
        (None without test data), every ``eval_every`` steps, at the end and, with
        ``evaluate_first``, before the first step of a fresh run. ``log_extras()``: more metrics
        with each train-loss report. A run with nothing left to train returns the stored final
        metrics.
        """
        config, runtime = self.config, self.runtime
        reporter = Reporter(
            self.out_dir,
            runtime,
            self.config.total_steps,
            start_step=self.step,
            callback=self.callback,
            progress=config.progress,
            tensorboard=config.tensorboard,
            tag=self.tag,
            description=self.description,
        )
        start = self.step
        running, running_n = 0.0, 0
        try:
            if evaluate_first and evaluate is not None and self.step == 0:
                # The untrained model's test metrics start the curve.
                self.metrics.update(evaluate())
                reporter.report(0, dict(self.metrics))
            while self.step < self.config.total_steps:
                loss = train_step()
                self.step += 1
                running += float(loss.detach())
                running_n += 1
                last = self.step == self.config.total_steps
                log_now = self.step % config.log_every == 0 or last
                eval_now = evaluate is not None and (self.step % config.eval_every == 0 or last)
                if log_now or eval_now:
                    now = all_reduce_mean({"losses/train": running / max(running_n, 1)}, runtime)
                    running, running_n = 0.0, 0
                    if log_extras is not None:
                        now.update(log_extras())
                    if eval_now:
                        now.update(evaluate())
                    self.metrics.update(now)
                    reporter.report(self.step, now)
                if self.step % config.checkpoint_every == 0 or last:
                    self.save(final=last)
        finally:
            reporter.close()
        if self.step == start and (self.out_dir / "meta.json").exists():
            # Already finished: the stored final metrics (with what was computed before).
            stored = checkpoint.read_meta(self.out_dir)["extra"].get("metrics", {})
            self.metrics = {**stored, **self.metrics}
        return self.metrics


@contextlib.contextmanager
def eval_mode(model: nn.Module) -> Iterator[None]:
    """``model.eval()`` and ``torch.no_grad()`` for the block, then back to training mode."""
    was = model.training
    model.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        model.train(was)
