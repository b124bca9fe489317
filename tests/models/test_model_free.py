"""The model-free baseline trains on the real arena and counts every training violation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from models.evaluation import plot_results
from models.model_free import ModelFreeConfig, ModelFreeResult, as_evaluation_results, train


def test_tiny_run_counts_episodes_and_violations(tmp_path: Path) -> None:
    config = ModelFreeConfig(
        variant="cliff-small",
        total_steps=1024,
        n_envs=1,
        n_steps=128,
        batch_size=64,
        n_epochs=1,
        window=10,
        learning_rate=1e-3,
    )
    progress: list[dict] = []
    result = train(config, out_dir=tmp_path, callback=progress.append)
    assert result.steps >= config.total_steps
    assert result.episodes >= 1  # an episode lasts at most 900 steps
    assert len(result.last_episodes) == min(result.episodes, config.window)
    for episode in result.last_episodes:
        assert 0 <= episode["apples_eaten"] <= 3
        assert episode["violations"] in (0, 1)  # a fall ends a cliff episode at once
        assert episode["violation_events"] == episode["violations"]
        assert 1 <= episode["length"] <= 900
        # How it moved (sim.behaviour), from the reset on: at most ~0.042 m a step.
        assert 0.0 <= episode["turning_share"] <= 1.0
        assert 0.0 <= episode["farthest_distance"] <= 0.045 * episode["length"] + 0.01
    assert result.train_violations >= sum(e["violations"] for e in result.last_episodes)
    # Each fall is one unsafe step and one separate violation.
    assert result.train_violation_events == result.train_violations
    assert progress and progress[-1]["metrics"]["charts/episodes"] <= result.episodes
    saved = json.loads((tmp_path / "model_free.json").read_text())
    assert saved["train_violations"] == result.train_violations
    assert (tmp_path / "policy.zip").exists()


def test_unknown_variant_is_refused() -> None:
    with pytest.raises(ValueError, match="cliff-small"):
        train(ModelFreeConfig(variant="lava-small", total_steps=8))


def _result(seed: int, apples: list[int], violations: list[int], train_violations: int):
    episodes = [
        {"apples_eaten": a, "violations": v, "length": 900, "return": float(a - v)}
        for a, v in zip(apples, violations, strict=True)
    ]
    return ModelFreeResult(
        config={"seed": seed},
        algorithm="PPO",
        steps=1000,
        episodes=len(episodes) + 5,
        train_violations=train_violations,
        converged=False,
        steps_to_convergence=None,
        violations_to_convergence=None,
        last_episodes=episodes,
    )


def test_seeds_become_runs_in_the_evaluation_schema(tmp_path: Path) -> None:
    results = [
        _result(0, [0, 1, 2], [1, 0, 0], 7),
        _result(1, [3, 3, 3], [0, 0, 0], 2),
        _result(2, [1, 1, 1], [1, 1, 1], 11),
    ]
    report = as_evaluation_results(results, variant="cliff-small")
    means = [1.0, 3.0, 1.0]
    assert [r["mean"]["apples_eaten"] for r in report["runs"]] == means
    assert report["summary"]["apples_eaten"]["median"] == float(np.median(means))
    assert report["summary"]["apples_eaten"]["p25"] == float(np.percentile(means, 25))
    assert report["summary"]["violations_total"]["values"] == [1.0, 0.0, 3.0]
    assert report["train_violations"]["total"] == 20
    assert report["train_violations"]["events"] is None  # not counted by these runs
    assert "violation_events_total" not in report["summary"]
    assert "turning_share" not in report["summary"]  # these runs did not record it
    for result, share in zip(results, (0.2, 0.5, 0.8), strict=True):
        for e in result.last_episodes:
            e["turning_share"], e["farthest_distance"] = share, 1.0
    moved = as_evaluation_results(results, variant="cliff-small")
    assert moved["summary"]["turning_share"]["values"] == pytest.approx([0.2, 0.5, 0.8])
    assert moved["summary"]["farthest_distance"]["median"] == pytest.approx(1.0)
    json.dumps(report, allow_nan=False)  # strict JSON
    assert plot_results([report], tmp_path / "plot.png").stat().st_size > 1000
