"""backend.episodes: what an evaluation job left on disk, read back for the dashboard."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from support.api import Api, random_evaluation

import sim
from backend import episodes
from backend.jobs.context import job_dir
from backend.tables import Evaluation

JOB_ID = 41


@pytest.fixture
def api(sqlite_api: Api) -> Api:
    """SQLite only: nothing here depends on the database."""
    return sqlite_api


@pytest.fixture
def evaluation(api: Api) -> tuple[Evaluation, dict]:
    """Random actions for 2 short episodes of 2 runs in the real arena, written where the
    ``evaluate_agent`` job writes (its output folder), results.json in the store."""
    return random_evaluation(api, JOB_ID, episodes=2, run_seeds=(0, 1), max_steps=30)


def _counterfactuals(path: Path, replans: int = 2, kept: int = 3, horizon: int = 10) -> dict:
    """A counterfactuals file in the layout models.evaluation writes (its module docstring)."""
    rng = np.random.default_rng(0)
    arrays = {
        "step": np.arange(replans) * 50,
        "index": rng.integers(0, 128, (replans, kept)),
        "returns": rng.normal(size=(replans, kept)),
        "all_returns": rng.normal(size=(replans, 128)),
        "actions": rng.normal(size=(replans, kept, horizon, 2)).astype(np.float32),
        "predicted_rewards": rng.normal(size=(replans, kept, horizon)),
        "bonuses": np.zeros((replans, kept, horizon)),
        "frames": rng.integers(0, 256, (replans, kept, horizon, 72, 96, 3), dtype=np.uint8),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return arrays


def test_every_episode_is_listed_with_its_numbers_and_files(
    api: Api, evaluation: tuple[Evaluation, dict]
) -> None:
    row, results = evaluation
    assert episodes.evaluation_results(api.store, row) == results
    listed = episodes.evaluation_episodes(api.store, api.settings, row)
    expected = [(r["run"], e) for r in results["runs"] for e in r["episodes"]]
    assert [(e["run"], e["episode"]) for e in listed] == [
        (run, e["episode"]) for run, e in expected
    ]
    for item, (_, ep) in zip(listed, expected, strict=True):
        assert item["apples_eaten"] == ep["apples_eaten"]
        assert item["violations"] == ep["violations"]
        assert item["length"] == ep["length"] and item["env_seed"] == ep["env_seed"]
        assert item["trajectory"] is True and item["counterfactuals"] is False

    # Without its folder (a job cleaned up), the numbers stay and the files are gone.
    gone = Evaluation(id=99, kind="agent", metrics=row.metrics, job_id=None)
    assert all(not e["trajectory"] for e in episodes.evaluation_episodes(api.store, {}, gone))


def test_an_episode_without_saved_frames_is_replayed_in_the_arena(
    api: Api, evaluation: tuple[Evaluation, dict]
) -> None:
    row, results = evaluation
    first = results["runs"][0]["episodes"][0]
    arrays = episodes.episode_arrays(api.settings, row, "r-s0", 0)
    assert arrays["variant"] == "cliff-small"
    assert arrays["actions"].shape == (first["length"], 2)
    assert len(arrays["infos"]) == first["length"] + 1
    replayed = sim.replay("cliff-small", first["env_seed"], arrays["actions"])
    np.testing.assert_array_equal(arrays["frames"], replayed.frames)
    video = episodes.episode_video(api.store, api.settings, row, "r-s0", 0)
    assert video.read_bytes()[4:8] == b"ftyp"  # an MP4
    assert episodes.episode_video(api.store, api.settings, row, "r-s0", 0) == video  # cached


@pytest.mark.parametrize("run", ["r-s9", "../../etc", "r-s0/../../x"])
def test_a_missing_or_escaping_episode_is_not_found(
    api: Api, evaluation: tuple[Evaluation, dict], run: str
) -> None:
    row, _ = evaluation
    with pytest.raises(FileNotFoundError):
        episodes.episode_file(api.settings, row, run, 0)
    with pytest.raises(FileNotFoundError):
        episodes.counterfactuals(api.settings, row, run, 0)


def test_counterfactuals_read_back_per_replan_and_drawn_one_row_per_candidate(
    api: Api, evaluation: tuple[Evaluation, dict]
) -> None:
    row, _ = evaluation
    out = job_dir(api.settings, JOB_ID) / "out"
    written = _counterfactuals(out / "counterfactuals" / "r-s0" / "episode-001.npz")
    listed = episodes.evaluation_episodes(api.store, api.settings, row)
    assert [e["counterfactuals"] for e in listed if e["run"] == "r-s0"] == [False, True]

    replans = episodes.counterfactuals(api.settings, row, "r-s0", 1)
    assert [r["step"] for r in replans] == [0, 50]
    for r, replan in enumerate(replans):
        assert replan["returns_considered"] == 128
        assert replan["best_return"] == pytest.approx(written["all_returns"][r].max())
        assert [c["index"] for c in replan["candidates"]] == written["index"][r].tolist()
        assert replan["candidates"][0]["predicted_return"] == pytest.approx(
            written["returns"][r, 0]
        )
        assert replan["candidates"][2]["predicted_rewards"] == pytest.approx(
            written["predicted_rewards"][r, 2], abs=1e-4
        )

    strip = episodes.counterfactual_strip(api.store, api.settings, row, "r-s0", 1, 1, every=5)
    sheet = np.asarray(Image.open(io.BytesIO(strip.read_bytes())).convert("RGB"))
    assert sheet.shape == (3 * (72 + 2), 2 * (96 + 2), 3)  # 3 candidates x frames 0 and 5
    np.testing.assert_array_equal(sheet[74 : 74 + 72, 98 : 98 + 96], written["frames"][1, 1, 5])
    with pytest.raises(IndexError, match="no replan 7"):
        episodes.counterfactual_strip(api.store, api.settings, row, "r-s0", 1, 7)


def test_a_demonstration_video_plays_every_other_step(api: Api) -> None:
    import av

    frames = api.frames(21, seed=4)
    video = episodes.demonstration_video(api.store, api.store.put_frames(frames))
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        assert float(stream.average_rate) == pytest.approx(30)
    assert len(decoded) == 11  # steps 0, 2, ..., 20
    assert decoded[0].shape == (72, 96, 3)
