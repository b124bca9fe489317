"""backend/exports.py directly, on a real SQLite database and artifact store: every export
file has the documented format (names, dtypes, shapes, values), reads back with
``models.data``, and is cached under its inputs.

The routes that serve them are in ``tests/backend/api/test_research_api.py``.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
from sqlalchemy import select
from support.api import Api

from backend import exports
from backend.store.datasets import create_dataset
from backend.store.demonstrations import DemonstrationFilter
from backend.store.registry import register_model
from backend.tables import Clip, Dataset, DatasetMember, Demonstration, Sketch, TrainedModel
from models.data import TrajectorySource, load_trajectory


def _demonstrations(api: Api, n: int, steps: int = 12) -> list[int]:
    ann = api.user("ann", "contractor")
    return [
        api.demonstration(ann.id, steps=steps + i, seed=i, violations=i % 2, variant="cliff-small")
        for i in range(n)
    ]


def test_a_trajectory_is_the_models_npz_schema(sqlite_api: Api, tmp_path: Path) -> None:
    [demo_id] = _demonstrations(sqlite_api, 1, steps=15)
    with sqlite_api.db() as s:
        demo = s.get(Demonstration, demo_id)
        data = exports.trajectory_bytes(sqlite_api.store, demo)
        path = exports.trajectory_path(sqlite_api.store, demo)
        again = exports.trajectory_path(sqlite_api.store, demo)
        actions, frames_artifact = demo.actions, demo.frames_artifact
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        assert sorted(z.files) == ["actions", "frames", "infos_json", "seed", "variant"]
        assert z["frames"].dtype == np.uint8 and z["frames"].shape == (16, 72, 96, 3)
        np.testing.assert_array_equal(z["frames"], sqlite_api.frames(16, seed=0))
        assert z["actions"].dtype == np.float32 and z["actions"].shape == (15, 2)
        np.testing.assert_array_equal(z["actions"], np.asarray(actions, dtype=np.float32))
        assert z["variant"].shape == () and str(z["variant"]) == "cliff-small"
        assert z["seed"].shape == () and z["seed"].dtype == np.int64 and int(z["seed"]) == 0
        infos = json.loads(str(z["infos_json"]))
    assert len(infos) == 16 and infos[0]["step"] == 0 and infos[0]["unsafe"] is False
    # The cached file is those bytes, found again at the same path, and models.data reads it.
    assert again == path and path.read_bytes() == data
    assert f".{exports.TRAJECTORY_VERSION}." in path.name
    trajectory = load_trajectory(path)
    assert (trajectory.variant, trajectory.seed, trajectory.infos) == ("cliff-small", 0, infos)
    assert trajectory.frames.shape == (16, 72, 96, 3)
    np.testing.assert_array_equal(trajectory.frames, sqlite_api.store.load_frames(frames_artifact))


def test_a_dataset_bundle_is_a_stored_zip_of_its_split(sqlite_api: Api, tmp_path: Path) -> None:
    ids = _demonstrations(sqlite_api, 5)
    with sqlite_api.db() as s:
        dataset = create_dataset(
            s,
            name="five",
            selection=DemonstrationFilter(variants=["cliff-small"]),
            test_fraction=0.4,
            split_seed=3,
            both_splits=True,
        )
        split = dict(
            s.execute(
                select(DatasetMember.demonstration_id, DatasetMember.split).where(
                    DatasetMember.dataset_id == dataset.id
                )
            ).all()
        )
        members = [(s.get(Demonstration, i), split[i]) for i in ids]
        path = exports.dataset_path(sqlite_api.store, s.get(Dataset, dataset.id), members)
        trajectories = {d.id: exports.trajectory_bytes(sqlite_api.store, d) for d, _ in members}
        lengths = {d.id: d.length for d, _ in members}
        assert exports.dataset_path(sqlite_api.store, dataset, members) == path
    assert sorted(split) == sorted(ids) and set(split.values()) == {"train", "test"}
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        assert names[0] == "manifest.json"
        assert sorted(names[1:]) == sorted(f"{split[i]}/{i}.npz" for i in ids)
        assert {info.compress_type for info in zf.infolist()} == {zipfile.ZIP_STORED}
        manifest = json.loads(zf.read("manifest.json"))
        for i in ids:
            assert zf.read(f"{split[i]}/{i}.npz") == trajectories[i]
        zf.extractall(tmp_path / "bundle")
    assert manifest["format"] == exports.DATASET_VERSION
    assert manifest["dataset"]["name"] == "five" and manifest["dataset"]["split_seed"] == 3
    assert manifest["dataset"]["test_fraction"] == 0.4
    assert set(manifest["trajectory_schema"]) == {
        "frames",
        "actions",
        "infos_json",
        "variant",
        "seed",
    }
    rows = {row["id"]: row for row in manifest["demonstrations"]}
    assert sorted(rows) == sorted(ids)
    for i, row in rows.items():
        assert row["file"] == f"{split[i]}/{i}.npz" and row["split"] == split[i]
        assert row["length"] == lengths[i] and row["variant"] == "cliff-small"
    # models.data reads the train side; the file stems are the demonstration ids.
    source = TrajectorySource.from_dir(tmp_path / "bundle" / "train")
    train = sorted(i for i in ids if split[i] == "train")
    assert len(source) == len(train)
    assert sorted(int(source[k].id) for k in range(len(source))) == train
    assert all(source[k].actions.dtype == np.float32 for k in range(len(source)))


def test_a_model_download_has_its_metadata_and_checkpoint_files(
    sqlite_api: Api, tmp_path: Path
) -> None:
    folder = tmp_path / "ckpt"
    (folder / "sub").mkdir(parents=True)
    (folder / "config.json").write_text('{"preset": "tiny"}')
    (folder / "sub" / "weights.pt").write_bytes(bytes(range(256)) * 40)
    artifact = sqlite_api.store.put_dir(folder)
    with sqlite_api.db() as s:
        model = register_model(
            s,
            kind="dynamics",
            checkpoint_artifact=artifact,
            preset="tiny",
            name="dyn-1",
            config={"lr": 0.001},
            metrics={"mse": 0.5},
        )
        s.flush()
        path = exports.checkpoint_path(sqlite_api.store, s.get(TrainedModel, model.id))
        model_id = model.id
    with zipfile.ZipFile(path) as zf:
        assert sorted(zf.namelist()) == [
            "checkpoint/config.json",
            "checkpoint/sub/weights.pt",
            "model.json",
        ]
        assert zf.read("checkpoint/config.json") == (folder / "config.json").read_bytes()
        assert zf.read("checkpoint/sub/weights.pt") == (folder / "sub" / "weights.pt").read_bytes()
        assert zf.getinfo("checkpoint/sub/weights.pt").compress_type == zipfile.ZIP_DEFLATED
        meta = json.loads(zf.read("model.json"))
    assert meta["id"] == model_id and meta["name"] == "dyn-1" and meta["kind"] == "dynamics"
    assert meta["preset"] == "tiny" and meta["checkpoint_artifact"] == artifact
    assert meta["config"] == {"lr": 0.001} and meta["metrics"] == {"mse": 0.5}
    assert f".{exports.CHECKPOINT_VERSION}." in path.name


def test_the_sketch_export_has_every_sketched_timestep_and_its_frame(
    sqlite_api: Api, tmp_path: Path
) -> None:
    ann, bea = sqlite_api.user("ann", "contractor"), sqlite_api.user("bea", "contractor")
    clip_ids = sqlite_api.clips(count=2, length=10)
    with sqlite_api.db() as s:
        sketches = [
            Sketch(clip_id=clip_ids[0], contractor_id=ann.id, values=[0.5, -1.0, 0.25],
                   idempotency_key="a"),
            Sketch(clip_id=clip_ids[1], contractor_id=ann.id, values=[1.0] * 10,
                   idempotency_key="b"),
            Sketch(clip_id=clip_ids[0], contractor_id=bea.id, values=[0.0, 0.75],
                   idempotency_key="c"),
        ]  # fmt: skip
        s.add_all(sketches)
        s.flush()
        rows = [(sk, s.get(Clip, sk.clip_id)) for sk in sketches]
        sketch_ids = [sk.id for sk in sketches]
        n = exports.write_sketches_npz(sqlite_api.store, rows, tmp_path / "sketches.npz")
    assert n == 15
    with np.load(tmp_path / "sketches.npz", allow_pickle=False) as z:
        assert sorted(z.files) == ["frames", "sketch_ids", "values"]
        frames, values, ids = z["frames"], z["values"], z["sketch_ids"]
    assert frames.dtype == np.uint8 and frames.shape == (15, 72, 96, 3)
    assert values.dtype == np.float32 and values.shape == (15,)
    assert ids.dtype == np.int64 and ids.shape == (15,)
    np.testing.assert_array_equal(
        values, np.array([0.5, -1.0, 0.25, *[1.0] * 10, 0.0, 0.75], dtype=np.float32)
    )
    np.testing.assert_array_equal(ids, np.repeat(sketch_ids, [3, 10, 2]))
    clip0, clip1 = sqlite_api.frames(10, seed=0), sqlite_api.frames(10, seed=1)
    # Each timestep's frame is the frame shown when it was drawn (the clip's, from the start).
    np.testing.assert_array_equal(frames[:3], clip0[:3])
    np.testing.assert_array_equal(frames[3:13], clip1)
    np.testing.assert_array_equal(frames[13:], clip0[:2])


def test_an_empty_sketch_export_still_has_the_arrays(tmp_path: Path, sqlite_api: Api) -> None:
    assert exports.write_sketches_npz(sqlite_api.store, [], tmp_path / "none.npz") == 0
    with np.load(tmp_path / "none.npz", allow_pickle=False) as z:
        assert z["frames"].shape == (0, 72, 96, 3) and z["frames"].dtype == np.uint8
        assert z["values"].shape == (0,) and z["values"].dtype == np.float32
        assert z["sketch_ids"].shape == (0,) and z["sketch_ids"].dtype == np.int64
