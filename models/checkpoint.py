"""Saving and loading trained models with the provenance the dashboard shows.

Layout of one model directory::

    <dir>/model.pt     the state_dict (weights only; ``torch.load(weights_only=True)``)
    <dir>/meta.json    {"kind": "dynamics" | "reward" | "sparse_reward",
                        "model_config": {...resolved model config...},
                        "train_config": {...resolved training config, if any...},
                        "preset": "tiny" | "small" | "paper" | null,
                        "data_version": "<hash or ids the caller passed>",
                        "code_version": {"package": ..., "git_commit": ..., "git_dirty": ...},
                        "saved_at": "<UTC ISO time>", "extra": {...step, metrics, ...}}
    <dir>/train_state*.pt  (training jobs only) optimiser and RNG state for resuming

A reward ensemble directory holds ``ensemble.json`` ({"kind": "reward_ensemble", "members":
["member_0", ...], ...same provenance keys}) and one model directory per member.

Files are written to a temporary name and renamed, so a run killed mid-save leaves the previous
checkpoint intact.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

import torch
from torch import nn

from models.configs import from_dict, to_dict
from models.dynamics import DynamicsConfig, DynamicsModel
from models.reward import RewardConfig, RewardEnsemble, RewardModel
from models.sparse_reward import SparseRewardClassifier, SparseRewardConfig

_KINDS: dict[str, tuple[type[nn.Module], type]] = {
    "dynamics": (DynamicsModel, DynamicsConfig),
    "reward": (RewardModel, RewardConfig),
    "sparse_reward": (SparseRewardClassifier, SparseRewardConfig),
}


def _kind_of(model: nn.Module) -> str:
    model = getattr(model, "module", model)  # unwrap DistributedDataParallel
    for kind, (cls, _) in _KINDS.items():
        if isinstance(model, cls):
            return kind
    raise TypeError(f"don't know how to checkpoint a {type(model).__name__}")


def code_version() -> dict[str, Any]:
    """Package version and, when run from a git checkout, the commit and whether it is dirty."""
    try:
        package = metadata.version("request3d")
    except metadata.PackageNotFoundError:
        package = None
    info: dict[str, Any] = {"package": package, "git_commit": None, "git_dirty": None}
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5
        )
        if commit.returncode == 0:
            info["git_commit"] = commit.stdout.strip()
            dirty = subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no", "--", "models"],
                cwd=root,
                capture_output=True,
                text=True,
                timeout=5,
            )
            info["git_dirty"] = bool(dirty.stdout.strip()) if dirty.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` via a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Atomically write pretty JSON."""
    atomic_write_bytes(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())


def _provenance(preset: str | None, data_version: str | None) -> dict[str, Any]:
    return {
        "preset": preset,
        "data_version": data_version,
        "code_version": code_version(),
        "saved_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def save(
    path_dir: str | Path,
    model: nn.Module,
    config: Any,
    extra: dict[str, Any] | None = None,
    *,
    preset: str | None = None,
    data_version: str | None = None,
    train_config: Any = None,
) -> Path:
    """Save ``model`` (weights) and its provenance into ``path_dir`` (created)."""
    path = Path(path_dir)
    path.mkdir(parents=True, exist_ok=True)
    kind = _kind_of(model)
    module = getattr(model, "module", model)
    state = {k: v.detach().cpu() for k, v in module.state_dict().items()}
    atomic_torch_save(state, path / "model.pt")
    meta = {
        "kind": kind,
        "model_config": to_dict(config),
        "train_config": to_dict(train_config) if train_config is not None else None,
        "extra": extra or {},
        **_provenance(preset, data_version),
    }
    write_json(path / "meta.json", meta)
    return path


def read_meta(path_dir: str | Path) -> dict[str, Any]:
    """The ``meta.json`` (or ``ensemble.json``) of a checkpoint directory."""
    path = Path(path_dir)
    for name in ("meta.json", "ensemble.json"):
        if (path / name).exists():
            return json.loads((path / name).read_text())
    raise FileNotFoundError(f"{path} holds no meta.json or ensemble.json; is it a checkpoint?")


def _load(path_dir: str | Path, kind: str, map_location: Any) -> nn.Module:
    path = Path(path_dir)
    meta = read_meta(path)
    if meta.get("kind") != kind:
        raise ValueError(f"{path} holds a {meta.get('kind')!r} checkpoint, expected {kind!r}")
    cls, cfg_cls = _KINDS[kind]
    model = cls(from_dict(cfg_cls, meta["model_config"]))
    state = torch.load(path / "model.pt", map_location=map_location, weights_only=True)
    model.load_state_dict(state)
    return model.to(map_location).eval() if map_location is not None else model.eval()


def load_dynamics(path_dir: str | Path, map_location: Any = "cpu") -> DynamicsModel:
    """The dynamics model in ``path_dir``, in eval mode."""
    return _load(path_dir, "dynamics", map_location)  # type: ignore[return-value]


def load_reward_model(path_dir: str | Path, map_location: Any = "cpu") -> RewardModel:
    """One reward model directory, in eval mode."""
    return _load(path_dir, "reward", map_location)  # type: ignore[return-value]


def load_sparse_reward(path_dir: str | Path, map_location: Any = "cpu") -> SparseRewardClassifier:
    """The sparse-feedback classifier in ``path_dir``, in eval mode."""
    return _load(path_dir, "sparse_reward", map_location)  # type: ignore[return-value]


def save_ensemble_index(
    path_dir: str | Path,
    members: list[str],
    extra: dict[str, Any] | None = None,
    *,
    preset: str | None = None,
    data_version: str | None = None,
) -> Path:
    """Write ``ensemble.json`` listing member directories (relative names)."""
    path = Path(path_dir)
    path.mkdir(parents=True, exist_ok=True)
    write_json(
        path / "ensemble.json",
        {
            "kind": "reward_ensemble",
            "members": members,
            "extra": extra or {},
            **_provenance(preset, data_version),
        },
    )
    return path


def load_reward_ensemble(path_dir: str | Path, map_location: Any = "cpu") -> RewardEnsemble:
    """A reward ensemble directory (or a single reward model directory, as a 1-member
    ensemble), in eval mode."""
    path = Path(path_dir)
    if (path / "ensemble.json").exists():
        names = read_meta(path)["members"]
        members = [load_reward_model(path / n, map_location) for n in names]
    else:
        members = [load_reward_model(path, map_location)]
    return RewardEnsemble(members).eval()
