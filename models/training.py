"""Plumbing shared by the training jobs: devices, torchrun/DDP, seeding, mixed precision,
checkpoint + resume with RNG state, and progress reporting (callback, tqdm, TensorBoard,
``metrics.jsonl``).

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
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from models.checkpoint import atomic_torch_save
from models.runtime import autocast_dtype, resolve_precision

Callback = Callable[[dict[str, Any]], None]
"""Receives ``{"step": int, "total_steps": int, "metrics": {"losses/train": ..., ...}}``."""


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
