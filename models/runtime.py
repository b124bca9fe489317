"""Where the models run and in what number format: one home for the device and the precision
that training, the planner and query synthesis all use.

One precision vocabulary, :data:`PRECISIONS` (``auto``, ``float32``, ``bfloat16``), and one
:func:`autocast`. The training configs' ``amp`` setting says the same with the words it had
before the vocabulary was shared (``none`` = ``float32``, ``bf16`` = ``bfloat16``); both
spellings are accepted everywhere.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import torch

PRECISIONS = ("auto", "float32", "bfloat16")
"""The precision names: ``auto`` picks ``bfloat16`` where the hardware computes it natively."""

PRECISION_ALIASES = {"none": "float32", "bf16": "bfloat16"}
"""Older spellings (the training configs' ``amp``), still accepted."""


def resolve_device(device: str) -> torch.device:
    """'auto' -> CUDA when present, else CPU; anything else as torch reads it."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def cpu_supports_bf16() -> bool:
    """Whether this CPU has native bfloat16 dot products (AVX-512 BF16 or AMX), the case
    where bf16 autocast pays off (PLATFORM-NOTES: about 2.4x the float32 matmul peak)."""
    try:
        if not torch.ops.mkldnn._is_mkldnn_bf16_supported():
            return False
    except (AttributeError, RuntimeError):
        return False
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def resolve_precision(precision: str, device: torch.device, *, setting: str = "precision") -> str:
    """``precision`` (a name of :data:`PRECISIONS` or an alias) as 'float32' or 'bfloat16' on
    ``device``: 'auto' -> 'bfloat16' on CUDA with bf16 and on CPUs with native bf16, else
    'float32'. ``setting`` names the setting in the error message."""
    name = PRECISION_ALIASES.get(precision, precision)
    if name not in PRECISIONS:
        raise ValueError(
            f"{setting} must be 'auto', 'float32' or 'bfloat16' (or the older 'none' / 'bf16'), "
            f"got {precision!r}"
        )
    if name != "auto":
        return name
    if device.type == "cuda":
        return "bfloat16" if torch.cuda.is_bf16_supported() else "float32"
    if device.type == "cpu":
        # oneDNN also "supports" bf16 on AVX-512 CPUs without bf16 dot products, by
        # converting to float32, which is no faster: ask for the native instructions.
        return "bfloat16" if cpu_supports_bf16() else "float32"
    return "float32"


def autocast_dtype(precision: str) -> torch.dtype | None:
    """The autocast dtype of a resolved precision; None for float32 (no autocast)."""
    return torch.bfloat16 if precision == "bfloat16" else None


def autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    """bf16 autocast for a resolved 'bfloat16', a no-op context for 'float32'."""
    dtype = autocast_dtype(precision)
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)
