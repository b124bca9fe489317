"""Reward ensemble training on synthetic sketches; the ensemble API the planner uses."""

import numpy as np
import pytest
import torch
from support.models import quiet

from models import checkpoint, diagnostics, presets, train_reward
from models.configs import replace
from models.frames import to_tensor
from models.reward import RewardEnsemble, RewardModel


def tiny_config(**changes):
    return quiet(presets.get("tiny").reward_train, **changes)


def test_reward_model_learns_sketches(tmp_path, sketches):
    train, test = sketches.split(0.2, seed=0)
    metrics = train_reward.train(
        tiny_config(total_steps=125, eval_every=125, num_seeds=1, batch_size=16),
        train=train,
        test=test,
        out_dir=tmp_path,
    )
    for g in ("apple", "hazard", "neither"):
        assert f"losses/test_{g}" in metrics
    # losses/test is the mean of the group losses; the best constant prediction scores the
    # mean over groups of E[(v - c)^2]. Stated margin: at most half of that (observed ~0.3x).
    c = float(test.values.mean())
    constant = float(np.mean([((test.values[test.groups == g] - c) ** 2).mean() for g in range(3)]))
    assert metrics["losses/test"] < 0.5 * constant, (metrics, constant)
    # the diagnostics agree with the training job's per-group numbers
    ensemble = checkpoint.load_reward_ensemble(tmp_path)
    report = diagnostics.reward_group_losses(ensemble, test)
    assert abs(report["groups"]["apple"]["loss"] - metrics["losses/test_apple"]) < 1e-5
    assert abs(report["loss"] - metrics["losses/test"]) < 1e-5


def test_ensemble_of_seeds(tmp_path, sketches):
    train, test = sketches.split(0.2, seed=0)
    seen = []
    train_reward.train(
        tiny_config(total_steps=3, log_every=1, num_seeds=2),
        train=train,
        test=test,
        out_dir=tmp_path,
        callback=seen.append,
    )
    assert [(d["member"], d["step"]) for d in seen] == [(m, s) for m in (0, 1) for s in (1, 2, 3)]
    ensemble = checkpoint.load_reward_ensemble(tmp_path)
    assert len(ensemble) == 2 and not ensemble.training
    meta = checkpoint.read_meta(tmp_path)
    assert meta["kind"] == "reward_ensemble" and meta["members"] == ["member_0", "member_1"]
    member_meta = checkpoint.read_meta(tmp_path / "member_1")
    assert member_meta["extra"]["seed"] == 1 and member_meta["preset"] == "tiny"
    # different seeds -> different members -> a non-zero spread
    with torch.no_grad():
        mean, std = ensemble.predict(to_tensor(test.frames[:8]))
    assert mean.shape == std.shape == (8,) and float(std.mean()) > 0


def test_rerun_skips_finished_members(tmp_path, sketches):
    cfg = tiny_config(total_steps=3, log_every=1, num_seeds=2)
    train_reward.train(cfg, train=sketches, out_dir=tmp_path)
    again = []
    train_reward.train(cfg, train=sketches, out_dir=tmp_path, callback=again.append)
    assert again == []


def test_ensemble_predict_has_gradients():
    torch.manual_seed(0)
    cfg = presets.get("tiny").reward
    ens = RewardEnsemble([RewardModel(cfg), RewardModel(cfg), RewardModel(cfg)]).eval()
    frames = torch.rand(4, 3, 72, 96, requires_grad=True)
    mean, std = ens.predict(frames)
    (mean.sum() - std.sum()).backward()
    assert frames.grad is not None and float(frames.grad.abs().sum()) > 0
    seq = torch.rand(2, 5, 3, 72, 96)
    torch.testing.assert_close(
        ens.rewards(seq), ens.predict(seq.reshape(10, 3, 72, 96))[0].reshape(2, 5)
    )
    single, _ = RewardEnsemble([ens.members[0]]).predict(frames)
    torch.testing.assert_close(single, ens.members[0](frames))


def test_ranking_finds_mis_sketched_clip(sketches):
    # Flip the sign of one sketch: a model fit to the others ranks it worst.
    values = sketches.values.copy()
    bad = sketches.sketch_ids == "sketch3"
    values[bad] = -values[bad]

    class Oracle(torch.nn.Module):
        """Stands in for a model that learned the true values (frames come in order)."""

        def __init__(self):
            super().__init__()
            self.seen = 0

        def forward(self, x):
            out = torch.as_tensor(sketches.values[self.seen : self.seen + len(x)])
            self.seen += len(x)
            return out

    from models.data import SketchSource

    corrupted = SketchSource(sketches.frames[:160], values[:160], sketches.sketch_ids[:160])
    ranking = diagnostics.rank_sketches_by_loss(Oracle(), corrupted)
    assert ranking[0]["sketch_id"] == "sketch3" and ranking[0]["loss"] > 0
    assert all(r["loss"] < 1e-9 for r in ranking[1:])
    assert sum(r["timesteps"] for r in ranking) == 160


def test_weight_average_is_what_is_evaluated_saved_and_resumed(tmp_path, sketches):
    train, test = sketches.split(0.2, seed=0)
    cfg = tiny_config(
        total_steps=6, checkpoint_every=3, eval_every=3, log_every=3, num_seeds=1, ema_decay=0.5
    )
    straight = tmp_path / "straight"
    seen = []
    train_reward.train(cfg, train=train, test=test, out_dir=straight, callback=seen.append)
    member = straight / "member_0"
    state = torch.load(member / "train_state.pt", weights_only=False)
    saved = checkpoint.load_reward_model(member).state_dict()
    last = state["model"]
    average = state["extra"]["ema"]
    assert all(torch.equal(saved[k], average[k]) for k in saved)  # the average is saved
    assert any(not torch.equal(saved[k], last[k]) for k in saved)  # not the last iterate
    # the reported test loss is the average's
    model = checkpoint.load_reward_model(member)
    assert (
        abs(
            train_reward.group_losses(model, test, torch.device("cpu"))["losses/test"]
            - seen[-1]["metrics"]["losses/test"]
        )
        < 1e-6
    )
    # stopped after 3 steps and continued: the same average as without the stop
    stopped = tmp_path / "stopped"
    train_reward.train(replace(cfg, total_steps=3), train=train, test=test, out_dir=stopped)
    train_reward.train(cfg, train=train, test=test, out_dir=stopped)
    resumed = checkpoint.load_reward_model(stopped / "member_0").state_dict()
    assert all(torch.equal(resumed[k], saved[k]) for k in saved)


def test_weight_average_decay_must_be_below_one(tmp_path, sketches):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match="ema_decay"):
        train_reward.train(tiny_config(ema_decay=1.0, num_seeds=1), train=sketches, out_dir=out)
    assert not out.exists()  # nothing written
