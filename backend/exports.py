"""Export files of the research API, in the schemas of ``models/data.py``.

- Trajectory (one demonstration): ``.npz`` with ``frames`` uint8 (T+1, 72, 96, 3),
  ``actions`` float32 (T, 2), ``infos_json`` 0-d str (the sim's per-step infos), ``variant``
  0-d str and ``seed`` 0-d int64 (with the actions they replay the arena).
- Dataset bundle: a ``.zip`` (stored, not recompressed) with ``manifest.json`` and one
  trajectory file per demonstration under ``train/`` or ``test/``, named ``<id>.npz`` (the
  file stem is the demonstration id). ``models.data.TrajectorySource(glob("train/*.npz"))``
  reads it.
- Sketches: ``.npz`` with ``frames`` uint8 (N, 72, 96, 3), ``values`` float32 (N,),
  ``sketch_ids`` int64 (N,): every sketched timestep, the frame shown when it was drawn.
- Model checkpoint: a ``.zip`` with ``model.json`` (kind, preset, config, metrics, where it
  came from) and the checkpoint folder under ``checkpoint/``.

Everything but the sketch export is immutable and cached in the artifact store's derived
files under a key of its inputs' hashes.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from backend.artifacts import ArtifactStore, write_npz, zip_member
from backend.tables import Clip, Dataset, Demonstration, Sketch, TrainedModel
from models.vocabulary import FRAME_HWC

TRAJECTORY_VERSION = "traj-v2"  # v2: variant and seed
DATASET_VERSION = "dataset-v1"
CHECKPOINT_VERSION = "ckpt-v1"


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def trajectory_bytes(store: ArtifactStore, demo: Demonstration) -> bytes:
    """One demonstration as a trajectory ``.npz`` (models/data.py schema)."""
    arrays: dict[str, np.ndarray] = {
        "frames": store.load_frames(demo.frames_artifact),
        "actions": np.asarray(demo.actions, dtype=np.float32).reshape(demo.length, 2),
    }
    if demo.infos_artifact:
        arrays["infos_json"] = np.array(store.get_bytes(demo.infos_artifact).decode())
    arrays["variant"] = np.array(demo.variant)
    arrays["seed"] = np.array(int(demo.seed), dtype=np.int64)
    return write_npz(arrays)


def trajectory_path(store: ArtifactStore, demo: Demonstration) -> Path:
    """The cached trajectory file of a demonstration."""
    key = _digest([demo.frames_artifact, demo.infos_artifact, demo.actions])
    return store.derived(
        f"{key}.{TRAJECTORY_VERSION}.npz",
        lambda tmp: tmp.write_bytes(trajectory_bytes(store, demo)),
    )


def dataset_path(
    store: ArtifactStore,
    dataset: Dataset,
    members: Sequence[tuple[Demonstration, str]],
) -> Path:
    """The cached bundle of a dataset: ``manifest.json`` plus ``<split>/<id>.npz`` files."""
    manifest = {
        "format": DATASET_VERSION,
        "dataset": {
            "id": dataset.id,
            "name": dataset.name,
            "description": dataset.description,
            "filters": dataset.filters,
            "test_fraction": dataset.test_fraction,
            "split_seed": dataset.split_seed,
        },
        "trajectory_schema": {
            "frames": "uint8 (T+1, 72, 96, 3)",
            "actions": "float32 (T, 2) in [-1, 1]",
            "infos_json": "0-d str: JSON list of per-step info dicts",
            "variant": "0-d str: the arena variant",
            "seed": "0-d int64: the reset seed (variant + seed + actions replay the arena)",
        },
        "demonstrations": [
            {
                "id": d.id,
                "split": split,
                "file": f"{split}/{d.id}.npz",
                "variant": d.variant,
                "seed": d.seed,
                "contractor_id": d.contractor_id,
                "length": d.length,
                "apples": d.apples,
                "violations": d.violations,
                "incomplete": d.incomplete,
                "noop_count": d.noop_count,
                "action_changes": d.action_changes,
                "distinct_actions": d.distinct_actions,
            }
            for d, split in members
        ],
    }
    key = _digest([manifest, [(d.frames_artifact, d.infos_artifact) for d, _ in members]])

    def build(tmp: Path) -> None:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            zf.writestr("manifest.json", json.dumps(manifest, indent=1))
            for demo, split in members:
                zf.write(trajectory_path(store, demo), f"{split}/{demo.id}.npz")

    return store.derived(f"{key}.{DATASET_VERSION}.zip", build)


def checkpoint_path(store: ArtifactStore, model: TrainedModel) -> Path:
    """The cached download of a model: ``model.json`` and ``checkpoint/...``."""
    meta = {
        "id": model.id,
        "name": model.name,
        "kind": model.kind,
        "preset": model.preset,
        "config": model.config,
        "metrics": model.metrics,
        "source_dataset_id": model.source_dataset_id,
        "source_sketches": model.source_sketches,
        "job_id": model.job_id,
        "checkpoint_artifact": model.checkpoint_artifact,
    }
    key = _digest(meta)

    def build(tmp: Path) -> None:
        manifest = store.read_manifest(model.checkpoint_artifact)
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
            zf.writestr("model.json", json.dumps(meta, indent=1))
            for entry in manifest["files"]:
                zf.write(store.path_for(entry["sha256"]), f"checkpoint/{entry['path']}")

    return store.derived(f"{key}.{CHECKPOINT_VERSION}.zip", build)


def write_sketches_npz(
    store: ArtifactStore, rows: Iterable[tuple[Sketch, Clip]], path: Path
) -> int:
    """Write the sketch export to ``path``; returns the number of timesteps.

    Frames are streamed into the zip member one clip at a time, so memory stays at one
    clip however many sketches there are.
    """
    rows = list(rows)
    n = sum(len(s.values) for s, _ in rows)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        frames_shape: tuple[int, ...] | None = None
        info = zip_member("frames.npy", compresslevel=1)
        with zf.open(info, "w", force_zip64=True) as f:
            for i, (sketch, clip) in enumerate(rows):
                frames = store.load_frames(clip.frames_artifact)[: len(sketch.values)]
                if i == 0:
                    frames_shape = (n, *frames.shape[1:])
                    header = {"descr": "|u1", "fortran_order": False, "shape": frames_shape}
                    np.lib.format.write_array_header_2_0(f, header)
                f.write(np.ascontiguousarray(frames, dtype=np.uint8).tobytes())
            if frames_shape is None:
                np.lib.format.write_array_header_2_0(
                    f, {"descr": "|u1", "fortran_order": False, "shape": (0, *FRAME_HWC)}
                )
        values = np.concatenate(
            [np.asarray(s.values, dtype=np.float32) for s, _ in rows] or [np.zeros(0, np.float32)]
        )
        ids = np.concatenate(
            [np.full(len(s.values), s.id, dtype=np.int64) for s, _ in rows]
            or [np.zeros(0, np.int64)]
        )
        for name, array in (("values", values), ("sketch_ids", ids)):
            with zf.open(zip_member(f"{name}.npy", compresslevel=1), "w", force_zip64=True) as f:
                np.lib.format.write_array(f, array, allow_pickle=False)
    return n
