"""Query synthesis with tiny models: the optimised objectives move the predicted reward the
right way, clips are reproducible from their provenance, and the job writes its files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from models import checkpoint, presets, synthetic
from models.data import TrajectorySource, save_trajectory
from models.dynamics import DynamicsModel
from models.reward import RewardEnsemble, RewardModel
from models.synthesis import (
    SynthesisConfig,
    load_query,
    model_version,
    plan_batches,
    random_action_sequences,
    resynthesize,
    run,
    synthesize,
)


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    preset = presets.get("tiny")
    return DynamicsModel(preset.dynamics), RewardEnsemble(
        [RewardModel(preset.reward) for _ in range(2)]
    )


@pytest.fixture(scope="module")
def held_out() -> TrajectorySource:
    return TrajectorySource.from_arrays(synthetic.trajectories(5, 24, seed=3))


def small(**changes) -> SynthesisConfig:
    base = dict(
        num_queries=4,
        batch_size=4,
        clip_frames=8,
        prefix_frames_max=6,
        optimiser_steps=6,
        learning_rate=0.2,
        precision="float32",
    )
    return SynthesisConfig(**{**base, **changes})


def values(queries, key: str) -> np.ndarray:
    return np.array([q.provenance[key] for q in queries])


def test_max_reward_raises_and_min_reward_lowers_the_predicted_return(models, held_out) -> None:
    dynamics, reward = models
    up = synthesize(small(objective="max_reward"), dynamics, reward, held_out)
    down = synthesize(small(objective="min_reward"), dynamics, reward, held_out)
    # Same seed: same start states and the same random initialisation for both objectives.
    np.testing.assert_array_equal(
        values(up, "initial_objective_value"), values(down, "initial_objective_value")
    )
    assert (values(up, "final_objective_value") > values(up, "initial_objective_value")).all()
    assert (values(down, "final_objective_value") < values(down, "initial_objective_value")).all()
    for q in up + down:
        # The reported value is the mean predicted reward of the frames that were kept.
        assert q.provenance["final_objective_value"] == pytest.approx(
            float(q.predicted_rewards.mean()), abs=1e-6
        )
        assert q.frames.shape == (8, 72, 96, 3) and q.frames.dtype == np.uint8
        assert q.actions.shape == (8, 2) and np.abs(q.actions).max() <= 1.0
        assert q.provenance["optimiser"] == {"name": "adam", "steps": 6, "learning_rate": 0.2}


def test_reward_uncertainty_raises_the_ensemble_spread(models, held_out) -> None:
    dynamics, reward = models
    qs = synthesize(small(objective="reward_uncertainty"), dynamics, reward, held_out)
    assert (values(qs, "final_objective_value") > values(qs, "initial_objective_value")).all()
    for q in qs:
        assert q.provenance["final_objective_value"] == pytest.approx(
            float(q.predicted_reward_std.mean()), abs=1e-6
        )


def test_uncertainty_needs_an_ensemble(models, held_out) -> None:
    dynamics, reward = models
    with pytest.raises(ValueError, match="at least 2 members"):
        synthesize(
            small(objective="reward_uncertainty"),
            dynamics,
            RewardEnsemble([reward.members[0]]),
            held_out,
        )


def test_random_queries_follow_the_random_actions_process(models, held_out) -> None:
    dynamics, _ = models
    qs = synthesize(small(objective="random", num_queries=3), dynamics, None, held_out)
    allowed = {(1.0, 0.0), (0.0, 1.0), (0.0, -1.0)}
    for q in qs:
        assert {tuple(a) for a in q.actions.tolist()} <= allowed
        assert np.isnan(q.predicted_rewards).all()
        assert q.provenance["optimiser"]["steps"] == 0
        assert q.provenance["reward_version"] is None
    seqs = random_action_sequences(3, 8, seed=0, batch_index=0)
    np.testing.assert_array_equal(np.stack([q.actions for q in qs]), seqs.numpy())


def test_batches_share_a_prefix_length_and_are_seeded(held_out) -> None:
    config = small(num_queries=10, batch_size=4, prefix_frames_min=2, prefix_frames_max=20)
    batches = plan_batches(config, held_out)
    assert [len(b.trajectories) for b in batches] == [4, 4, 2]
    assert all(2 <= b.prefix_frames <= 20 for b in batches)
    assert plan_batches(config, held_out) == batches
    assert plan_batches(small(num_queries=10, seed=1), held_out) != batches


def test_default_start_states_reach_well_into_the_episodes() -> None:
    # Clips from only the first 50 frames all start by the spawn point and, in cliff-small,
    # almost never come near the edge (docs/results/history.md, "query rounds from
    # deeper start states"); by default the prefix is drawn from up to half an episode, and
    # never longer than a trajectory.
    frames = np.zeros((901, 72, 96, 3), np.uint8)
    actions = np.zeros((900, 2), np.float32)
    short = (frames[:120], actions[:119])
    source = TrajectorySource.from_arrays([(frames, actions), (frames, actions), short])
    config = SynthesisConfig(num_queries=400, batch_size=4)
    assert config.prefix_frames_max == 450
    batches = plan_batches(config, source)
    prefixes = np.array([b.prefix_frames for b in batches])
    assert prefixes.min() >= 1 and prefixes.max() <= 450
    assert (prefixes > 300).mean() > 0.2 and (prefixes <= 50).mean() < 0.25
    for b in batches:
        if b.prefix_frames > 120:
            assert "2" not in b.trajectories  # the 120-frame trajectory is too short


def test_synthesis_is_reproducible_from_provenance(models, held_out) -> None:
    dynamics, reward = models
    config = small(objective="max_reward", num_queries=6, batch_size=4)
    queries = synthesize(config, dynamics, reward, held_out)
    assert [q.query_id for q in queries] == [f"q{i:05d}" for i in range(6)]
    for q in (queries[1], queries[5]):  # one from each batch
        again = resynthesize(json.loads(json.dumps(q.provenance)), dynamics, reward, held_out)
        assert again.query_id == q.query_id
        np.testing.assert_array_equal(again.frames, q.frames)
        np.testing.assert_array_equal(again.actions, q.actions)
        np.testing.assert_array_equal(again.predicted_rewards, q.predicted_rewards)
    p = queries[0].provenance
    assert p["dynamics_version"] == model_version(dynamics)
    assert p["reward_version"] == model_version(reward)
    assert p["start_state"] == {
        "trajectory": p["batch"]["trajectories"][0],
        "prefix_frames": p["batch"]["prefix_frames"],
    }
    assert p["seed"] == 0 and p["objective"] == "max_reward"
    # Other weights: refused rather than silently giving other frames.
    other = DynamicsModel(presets.get("tiny").dynamics)
    with pytest.raises(ValueError, match="dynamics_version"):
        resynthesize(p, other, reward, held_out)


def test_run_writes_the_documented_files(models, tmp_path: Path) -> None:
    dynamics, reward = models
    preset = presets.get("tiny")
    checkpoint.save(tmp_path / "dyn", dynamics, preset.dynamics)
    for i, m in enumerate(reward.members):
        checkpoint.save(tmp_path / "rew" / f"member_{i}", m, preset.reward)
    checkpoint.save_ensemble_index(tmp_path / "rew", ["member_0", "member_1"])
    for i, (frames, actions) in enumerate(synthetic.trajectories(3, 20, seed=9)):
        save_trajectory(tmp_path / "held_out" / f"demo{i}.npz", frames, actions)

    events = []
    config = small(objective="min_reward", num_queries=3, batch_size=2, optimiser_steps=2)
    queries = run(
        config,
        dynamics_dir=tmp_path / "dyn",
        reward_dir=tmp_path / "rew",
        start_states=tmp_path / "held_out",
        out_dir=tmp_path / "out",
        callback=events.append,
    )
    out = tmp_path / "out"
    index = json.loads((out / "queries.json").read_text())
    assert [e["id"] for e in index] == ["q00000", "q00001", "q00002"]
    resolved = json.loads((out / "config.json").read_text())
    assert resolved["config"]["objective"] == "min_reward"
    with np.load(out / index[0]["npz"]) as z:
        assert set(z.files) == {
            "frames",
            "actions",
            "predicted_rewards",
            "predicted_reward_std",
            "start_frame",
        }
        assert z["frames"].shape == (8, 72, 96, 3) and z["frames"].dtype == np.uint8
        assert z["start_frame"].shape == (72, 96, 3)
    loaded = load_query(out / index[2]["npz"])
    np.testing.assert_array_equal(loaded.frames, queries[2].frames)
    assert loaded.provenance["start_state"]["trajectory"].startswith("demo")
    # Progress like the training jobs: step / total_steps / metrics, ending at the total.
    assert events[-1]["step"] == events[-1]["total_steps"] == 2 * 3
    assert "synthesis/objective" in events[-1]["metrics"]
    # The loaded checkpoints reproduce the clip from its JSON provenance.
    again = resynthesize(
        loaded.provenance,
        checkpoint.load_dynamics(tmp_path / "dyn"),
        checkpoint.load_reward_ensemble(tmp_path / "rew"),
        tmp_path / "held_out",
    )
    np.testing.assert_array_equal(again.frames, loaded.frames)


def test_bad_settings_are_refused(models, held_out) -> None:
    dynamics, reward = models
    with pytest.raises(ValueError, match="objective must be one of"):
        synthesize(small(objective="best"), dynamics, reward, held_out)
    with pytest.raises(ValueError, match="needs a reward model"):
        synthesize(small(objective="max_reward"), dynamics, None, held_out)
