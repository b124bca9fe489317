"""The model-free baseline trains on the real arena and counts every training violation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from models.model_free import ModelFreeConfig, train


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
        assert 1 <= episode["length"] <= 900
    assert result.train_violations >= sum(e["violations"] for e in result.last_episodes)
    assert progress and progress[-1]["metrics"]["charts/episodes"] <= result.episodes
    saved = json.loads((tmp_path / "model_free.json").read_text())
    assert saved["train_violations"] == result.train_violations
    assert (tmp_path / "policy.zip").exists()


def test_unknown_variant_is_refused() -> None:
    with pytest.raises(ValueError, match="cliff-small"):
        train(ModelFreeConfig(variant="lava-small", total_steps=8))
