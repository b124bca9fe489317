"""The research API: demonstrations, datasets, sketches, models, evaluations, exports."""

from __future__ import annotations

import csv
import io
import json
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select
from support.api import Api, assert_error

from backend.store.clips import publish_clips
from backend.store.datasets import split_ids
from backend.store.registry import record_evaluation, register_model
from backend.store.stats import action_statistics
from backend.tables import Dataset, DatasetMember, ImmutableRowError, User
from models.data import load_trajectory


def _user_id(api: Api, username: str) -> int:
    with api.db() as session:
        return session.scalar(select(User.id).where(User.username == username))


def test_demonstrations_store_statistics_and_filters(api: Api) -> None:
    api.user("ann", "contractor")
    ann = _user_id(api, "ann")
    safe = api.demonstration(ann, steps=30, violations=0, seed=1)
    api.demonstration(ann, steps=25, violations=4, seed=2, variant="dangerous-blocks")
    api.demonstration(ann, steps=5, seed=3, incomplete=True)
    rita = api.login("rita", "researcher")

    listed = rita.get("/api/v1/demonstrations").json()
    assert listed["total"] == 3 and len(listed["items"]) == 3
    first = listed["items"][0]
    assert first["id"] == safe and first["length"] == 30 and first["violations"] == 0
    assert first["apples"] == 3  # running total in the infos: 30 // 10
    for key in ("noop_count", "action_changes", "distinct_actions"):
        assert isinstance(first[key], int)
    assert 1 <= first["distinct_actions"] <= 9
    only_safe = rita.get("/api/v1/demonstrations", params={"safe_only": True}).json()
    assert {d["id"] for d in only_safe["items"]} == {safe, safe + 2}
    complete_safe = rita.get(
        "/api/v1/demonstrations", params={"safe_only": True, "include_incomplete": False}
    ).json()
    assert [d["id"] for d in complete_safe["items"]] == [safe]
    variant = rita.get("/api/v1/demonstrations", params={"variant": "dangerous-blocks"}).json()
    assert [d["violations"] for d in variant["items"]] == [4]
    page = rita.get("/api/v1/demonstrations", params={"limit": 2, "offset": 2}).json()
    assert page["total"] == 3 and len(page["items"]) == 1 and page["offset"] == 2

    stats = rita.get("/api/v1/demonstrations/stats").json()
    assert stats["demonstrations"] == 3 and stats["safe"] == 2 and stats["incomplete"] == 1
    assert sum(stats["histograms"]["noop_count"]["counts"]) == 3

    download = rita.get(f"/api/v1/demonstrations/{safe}/trajectory.npz")
    assert download.status_code == 200
    with np.load(io.BytesIO(download.content)) as z:
        assert z["frames"].shape == (31, 72, 96, 3) and z["actions"].shape == (30, 2)
        assert np.array_equal(z["frames"], api.frames(31, seed=1))
        assert len(json.loads(str(z["infos_json"]))) == 31
    assert_error(rita.get("/api/v1/demonstrations/999"), 404, "not_found")


def test_action_statistics() -> None:
    actions = np.array([[0, 0], [0, 0], [1, 0], [1, 0], [0, -1], [0, 0]], dtype=float)
    assert action_statistics(actions) == {
        "noop_count": 3,
        "action_changes": 3,
        "distinct_actions": 3,
    }
    assert action_statistics(np.zeros((0, 2)))["distinct_actions"] == 0


def test_datasets_are_immutable_with_a_deterministic_split(api: Api, tmp_path: Path) -> None:
    api.user("ann", "contractor")
    api.user("bob", "contractor")
    ann, bob = _user_id(api, "ann"), _user_id(api, "bob")
    ids = [api.demonstration(ann, steps=8, seed=i) for i in range(8)]
    api.demonstration(ann, steps=8, violations=2, seed=20)
    api.demonstration(bob, steps=8, seed=30)
    olga = api.login("olga", "operator")
    body = {
        "name": "ann-safe",
        "filters": {"safe_only": True, "contractor_ids": [ann]},
        "test_fraction": 0.25,
        "split_seed": 7,
    }
    made = olga.post("/api/v1/datasets", json=body)
    assert made.status_code == 201, made.text
    dataset = made.json()
    assert (dataset["n_train"], dataset["n_test"]) == (6, 2)
    members = olga.get(f"/api/v1/datasets/{dataset['id']}/members").json()["items"]
    assert sorted(m["demonstration_id"] for m in members) == ids
    expected = split_ids(ids, test_fraction=0.25, seed=7)
    assert {m["demonstration_id"]: m["split"] for m in members} == expected
    assert split_ids(reversed(ids), test_fraction=0.25, seed=7) == expected

    # Same name again: refused; no update or delete routes; rows refuse ORM changes.
    assert_error(olga.post("/api/v1/datasets", json=body), 409, "conflict")
    assert olga.patch(f"/api/v1/datasets/{dataset['id']}", json={}).status_code == 405
    assert olga.delete(f"/api/v1/datasets/{dataset['id']}").status_code == 405
    with pytest.raises(ImmutableRowError), api.db() as session:
        session.get(Dataset, dataset["id"]).name = "renamed"
    with pytest.raises(ImmutableRowError), api.db() as session:
        session.delete(session.scalars(select(DatasetMember)).first())
    empty = {"name": "nothing", "filters": {"variants": ["no-such-variant"]}}
    assert_error(olga.post("/api/v1/datasets", json=empty), 409, "empty_dataset")
    unknown = {"name": "x", "filters": {"safe": True}}
    assert_error(olga.post("/api/v1/datasets", json=unknown), 422, "validation_error")
    # Researchers read datasets but do not make them.
    rita = api.login("rita", "researcher")
    assert_error(rita.post("/api/v1/datasets", json={**body, "name": "r"}), 403)

    export = rita.get(f"/api/v1/datasets/{dataset['id']}/export")
    assert export.status_code == 200 and export.headers["content-type"] == "application/zip"
    bundle = tmp_path / "bundle"
    with zipfile.ZipFile(io.BytesIO(export.content)) as zf:
        zf.extractall(bundle)
    manifest = json.loads((bundle / "manifest.json").read_text())
    assert manifest["dataset"]["name"] == "ann-safe"
    splits = {d["id"]: d["split"] for d in manifest["demonstrations"]}
    assert splits == expected
    for demo_id, split in expected.items():
        trajectory = load_trajectory(bundle / split / f"{demo_id}.npz")  # models/data.py reads it
        assert trajectory.actions.shape == (8, 2) and trajectory.frames.shape == (9, 72, 96, 3)
        assert trajectory.id == str(demo_id)
    # The export is immutable: the same bytes again, with a validator.
    again = rita.get(
        f"/api/v1/datasets/{dataset['id']}/export",
        headers={"If-None-Match": export.headers["etag"]},
    )
    assert again.status_code == 304


def _sketched(api: Api, clips: int = 2) -> list[int]:
    clip_ids = api.clips(clips)
    ann = api.login("ann", "contractor")
    for i in range(clips):
        lease = ann.get("/api/v1/sketch-queue/next").json()
        values = [(-1) ** i * 0.8] * 25 + [0.0] * 25
        response = ann.post(
            f"/api/v1/clips/{lease['clip_id']}/sketches",
            json={"values": values, "time_spent_s": 60 + i},
            headers={"Idempotency-Key": f"key-{i}"},
        )
        assert response.status_code == 201
    return clip_ids


def test_sketch_exports_json_csv_npz_and_statistics(api: Api) -> None:
    clip_ids = _sketched(api)
    rita = api.login("rita", "researcher")
    listed = rita.get("/api/v1/sketches").json()
    assert listed["total"] == 2
    first = listed["items"][0]
    assert first["provenance"]["objective"] == "random"
    assert first["provenance"]["clip_provenance"] == {"kind": "test", "index": 0}
    assert first["provenance"]["clip_length"] == 50 and first["time_spent_s"] == 60
    by_clip = rita.get("/api/v1/sketches", params={"clip_id": clip_ids[1]}).json()
    assert [s["clip_id"] for s in by_clip["items"]] == [clip_ids[1]]
    assert rita.get(f"/api/v1/sketches/{first['id']}").json() == first

    exported = rita.get("/api/v1/sketches/export.csv")
    assert exported.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(exported.text)))
    assert len(rows) == 100
    assert rows[0]["sketch_id"] == str(first["id"]) and float(rows[0]["value"]) == 0.8
    assert rows[0]["objective"] == "random" and rows[99]["frame_index"] == "49"
    assert "clip_provenance" not in rows[0]  # once per clip, in clips.csv
    clips = rita.get("/api/v1/sketches/clips.csv")
    assert clips.headers["content-type"].startswith("text/csv")
    clip_rows = list(csv.DictReader(io.StringIO(clips.text)))
    assert [r["clip_id"] for r in clip_rows] == [str(c) for c in sorted(set(clip_ids))]
    assert json.loads(clip_rows[0]["clip_provenance"]) == {"kind": "test", "index": 0}
    assert clip_rows[0]["clip_length"] == "50" and clip_rows[0]["objective"] == "random"
    assert sum(int(r["sketches"]) for r in clip_rows) == 2
    # Provenance is in the file once per clip, not once per sketched frame.
    assert clips.text.count('"kind"') == len(clip_rows) and '"kind"' not in exported.text
    one = rita.get("/api/v1/sketches/clips.csv", params={"clip_id": clip_ids[1]}).text
    assert [r["clip_id"] for r in csv.DictReader(io.StringIO(one))] == [str(clip_ids[1])]

    npz = rita.get("/api/v1/sketches/export.npz")
    with np.load(io.BytesIO(npz.content)) as z:
        assert z["frames"].shape == (100, 72, 96, 3) and z["values"].shape == (100,)
        assert np.array_equal(z["frames"][:50], api.frames(50, seed=0))
        assert z["sketch_ids"].tolist() == [first["id"]] * 50 + [first["id"] + 1] * 50
    # Rebuilt per request, validated by content: the same sketches, the same ETag and a 304.
    time.sleep(1.1)  # a validator from the temporary file's time would differ now
    again = rita.get("/api/v1/sketches/export.npz")
    assert again.content == npz.content and again.headers["etag"] == npz.headers["etag"]
    assert again.headers["cache-control"] == "private, no-cache"
    unchanged = rita.get(
        "/api/v1/sketches/export.npz", headers={"If-None-Match": npz.headers["etag"]}
    )
    assert unchanged.status_code == 304 and unchanged.content == b""

    stats = rita.get("/api/v1/sketches/stats").json()
    assert stats["sketches"] == 2 and stats["timesteps"] == 100
    assert stats["counts"]["above_0.7"] == {"sketches": 1, "timesteps": 25}
    assert stats["counts"]["below_-0.7"] == {"sketches": 1, "timesteps": 25}
    assert stats["counts"]["all_near_zero"]["timesteps"] == 50
    assert sum(stats["histograms"]["values"]["counts"]) == 100


def test_models_register_and_download_with_config(api: Api, tmp_path: Path) -> None:
    checkpoint = tmp_path / "ckpt"
    (checkpoint / "sub").mkdir(parents=True)
    (checkpoint / "model.pt").write_bytes(b"weights" * 100)
    (checkpoint / "sub" / "config.json").write_text('{"preset": "debug"}')
    digest = api.store.put_dir(checkpoint)
    with api.db() as session:
        model = register_model(
            session,
            kind="dynamics",
            preset="debug",
            checkpoint_artifact=digest,
            config={"lr": 0.001},
            metrics={"losses/test": 0.5},
            job_id=12,
        )
        record_evaluation(
            session,
            kind="agent",
            model_id=model.id,
            policy="mpc",
            variant="cliff-edge",
            metrics={"apples": 1.5, "violations": 0},
        )
        model_id = model.id
    rita = api.login("rita", "researcher")
    listed = rita.get("/api/v1/models", params={"kind": "dynamics"}).json()
    assert [m["id"] for m in listed["items"]] == [model_id]
    assert listed["items"][0]["metrics"] == {"losses/test": 0.5}
    assert rita.get("/api/v1/models", params={"kind": "reward"}).json()["total"] == 0
    download = rita.get(f"/api/v1/models/{model_id}/checkpoint")
    with zipfile.ZipFile(io.BytesIO(download.content)) as zf:
        meta = json.loads(zf.read("model.json"))
        assert meta["config"] == {"lr": 0.001} and meta["preset"] == "debug"
        assert zf.read("checkpoint/model.pt") == b"weights" * 100
        assert zf.read("checkpoint/sub/config.json") == b'{"preset": "debug"}'
    restored = api.store.materialize_dir(digest, tmp_path / "restored")
    assert (restored / "sub" / "config.json").read_text() == '{"preset": "debug"}'

    evaluations = rita.get("/api/v1/evaluations", params={"model_id": model_id}).json()
    assert evaluations["items"][0]["metrics"] == {"apples": 1.5, "violations": 0}
    one = rita.get(f"/api/v1/evaluations/{evaluations['items'][0]['id']}").json()
    assert one["policy"] == "mpc"
    artifact = rita.get(f"/api/v1/artifacts/{digest}")
    # Behind sign-in: a shared cache must not keep it, the caller's own may for a year.
    assert artifact.headers["cache-control"] == "private, max-age=31536000, immutable"
    assert artifact.headers["etag"] == f'"{digest}"'
    assert json.loads(artifact.content)["format"] == "request3d-dir-v1"
    assert_error(rita.get(f"/api/v1/artifacts/{'0' * 64}"), 404)
    assert_error(rita.get("/api/v1/artifacts/not-a-hash"), 422)


def test_rounds(api: Api) -> None:
    olga = api.login("olga", "operator")
    made = olga.post(
        "/api/v1/rounds", json={"objective": "max_reward", "n_clips": 10, "notes": "r2"}
    )
    assert made.status_code == 201, made.text
    assert made.json()["clips_published"] == 0
    with api.db() as session:
        publish_clips(
            session,
            round_id=made.json()["id"],
            clips=[{"frames_artifact": api.store.put_frames(api.frames(50)), "length": 50}],
        )
    got = olga.get(f"/api/v1/rounds/{made.json()['id']}").json()
    assert got["clips_published"] == 1 and got["objective"] == "max_reward"
    bad = olga.post("/api/v1/rounds", json={"objective": "best", "n_clips": 1})
    assert_error(bad, 422)
    missing = olga.post(
        "/api/v1/rounds", json={"objective": "random", "n_clips": 1, "model_ids": [9]}
    )
    assert_error(missing, 404)


def test_every_list_is_paginated_with_a_maximum(sqlite_api: Api) -> None:
    rita = sqlite_api.login("rita", "researcher")
    admin = sqlite_api.login("root", "admin")
    lists = [
        "/api/v1/demonstrations",
        "/api/v1/datasets",
        "/api/v1/models",
        "/api/v1/rounds",
        "/api/v1/clips",
        "/api/v1/sketches",
        "/api/v1/evaluations",
        "/api/v1/audit",
        "/api/v1/tokens",
        "/api/v1/jobs",
    ]
    for path in lists:
        page = rita.get(path, params={"limit": 500})
        assert page.status_code == 200, (path, page.text)
        assert {"items", "total", "limit", "offset"} <= set(page.json()), path
        assert_error(rita.get(path, params={"limit": 501}), 422)
        assert_error(rita.get(path, params={"offset": -1}), 422)
    assert admin.get("/api/v1/users", params={"limit": 500}).status_code == 200
    assert_error(admin.get("/api/v1/users", params={"limit": 501}), 422)


def test_publish_clips_validates(sqlite_api: Api) -> None:
    api = sqlite_api
    frames = api.store.put_frames(api.frames(51))
    with pytest.raises(ValueError, match="1 to 50 frames"), api.db() as session:
        publish_clips(session, round_id=None, clips=[{"frames_artifact": frames, "length": 51}])
    with pytest.raises(ValueError, match="SHA-256"), api.db() as session:
        publish_clips(session, round_id=None, clips=[{"frames_artifact": "x", "length": 5}])
