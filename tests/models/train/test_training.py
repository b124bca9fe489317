"""The one training loop (models.training.TrainLoop) under each trainer: a run stopped at a
checkpoint and continued gives the same curve and weights as one straight run, a finished run
is not trained again, and the runtime settings keep their flat names."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from support.models import labelled_clips, quiet

from models import checkpoint, presets, train_dynamics, train_reward, train_sparse_reward
from models.configs import from_dict, to_dict
from models.data import LabelSource
from models.train_dynamics import DynamicsTrainConfig
from models.train_reward import RewardTrainConfig
from models.train_sparse_reward import SparseRewardTrainConfig
from models.training import RuntimeConfig

CADENCE = {"total_steps": 4, "log_every": 1, "eval_every": 2, "checkpoint_every": 2}


def trainer(name: str, trajectories, sketches):
    """(train function, config, train data, test data, folder of one model) of a trainer."""
    tiny = presets.get("tiny")
    if name == "dynamics":
        train, test = trajectories.split(0.25, seed=0)
        return (
            train_dynamics.train,
            quiet(tiny.dynamics_train, eval_windows=4, **CADENCE),
            train,
            test,
            "",
        )
    if name == "reward":
        train, test = sketches.split(0.2, seed=0)
        cfg = quiet(tiny.reward_train, num_seeds=1, ema_decay=0.5, **CADENCE)
        return train_reward.train, cfg, train, test, "member_0"
    train, test = LabelSource(labelled_clips(6, 20), stack=5).split(0.25, seed=0)
    return train_sparse_reward.train, quiet(tiny.sparse_train, **CADENCE), train, test, ""


def curve(folder) -> list[tuple[int, dict[str, float]]]:
    rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    return [
        (r["step"], {k: v for k, v in r["metrics"].items() if k.startswith("losses/")})
        for r in rows
    ]


@pytest.mark.parametrize("name", ["dynamics", "reward", "sparse_reward"])
def test_a_stopped_run_continues_on_the_same_curve(tmp_path, trajectories, sketches, name):
    train_fn, cfg, train, test, member = trainer(name, trajectories, sketches)
    straight = train_fn(cfg, train=train, test=test, out_dir=tmp_path / "straight")
    half = from_dict(type(cfg), {**to_dict(cfg), "total_steps": 2})
    train_fn(half, train=train, test=test, out_dir=tmp_path / "stopped")
    seen = []
    resumed = train_fn(
        cfg, train=train, test=test, out_dir=tmp_path / "stopped", callback=seen.append
    )
    assert [d["step"] for d in seen] == [3, 4]  # continued after the checkpoint at 2
    a, b = tmp_path / "straight" / member, tmp_path / "stopped" / member
    assert curve(a) == curve(b)
    wa, wb = (torch.load(d / "model.pt", weights_only=False) for d in (a, b))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    drop = ("charts/frames_per_second", "members")
    assert {k: v for k, v in resumed.items() if k not in drop} == {
        k: v for k, v in straight.items() if k not in drop
    }
    # Finished: nothing is trained again and the stored final metrics come back.
    again = []
    repeat = train_fn(
        cfg, train=train, test=test, out_dir=tmp_path / "straight", callback=again.append
    )
    assert again == []
    for key in ("losses/train", "losses/test"):
        assert repeat[key] == straight[key]
    assert checkpoint.read_meta(a)["extra"]["finished"]


# The train_config of a checkpoint's meta.json as the code before the shared loop wrote it
# (its fields, flat): it still loads, and new checkpoints write the same fields.
OLD_FIELDS = {
    DynamicsTrainConfig: "model loss preset seed total_steps batch_size sequence_length lr "
    "grad_clip decoder_warmup_steps eval_every eval_windows log_every checkpoint_every amp "
    "channels_last device num_threads progress tensorboard data_version",
    RewardTrainConfig: "model preset seed num_seeds total_steps batch_size group_proportions lr "
    "weight_decay betas test_fraction ema_decay eval_every log_every checkpoint_every amp "
    "channels_last device num_threads progress tensorboard data_version",
    SparseRewardTrainConfig: "model preset seed total_steps batch_size class_proportions lr "
    "weight_decay betas test_fraction eval_every log_every checkpoint_every amp channels_last "
    "device num_threads progress tensorboard data_version",
}


@pytest.mark.parametrize("cls", list(OLD_FIELDS), ids=lambda c: c.__name__)
def test_the_flat_runtime_names_still_load(cls):
    config = cls()
    saved = to_dict(config)
    assert sorted(saved) == sorted(OLD_FIELDS[cls].split())
    assert issubclass(cls, RuntimeConfig)
    flat = {"amp": "none", "log_every": 7, "device": "cpu", "data_version": "v1"}
    loaded = from_dict(cls, json.loads(json.dumps({**saved, **flat})))
    assert loaded == dataclasses.replace(config, **flat)
    # The defaults each trainer had before the runtime fields were shared.
    assert (config.eval_every, config.checkpoint_every) == (
        (1000, 5000) if cls is DynamicsTrainConfig else (500, 2000)
    )


@pytest.mark.parametrize(
    "amp, dtype",
    [("none", None), ("float32", None), ("bf16", torch.bfloat16), ("bfloat16", torch.bfloat16)],
)
def test_one_precision_vocabulary(amp, dtype):
    from models.runtime import resolve_precision
    from models.training import resolve_amp

    cpu = torch.device("cpu")
    assert resolve_amp(amp, cpu) is dtype
    assert resolve_precision(amp, cpu) == ("bfloat16" if dtype else "float32")
    with pytest.raises(ValueError, match="amp must be"):
        resolve_amp("fp16", cpu)
