"""Training the dynamics model end to end on synthetic trajectories (tiny preset)."""

import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from support.models import quiet

from models import checkpoint, presets, synthetic, train_dynamics
from models.data import TrajectorySource, save_trajectory
from models.dynamics import DynamicsModel


def tiny_config(**changes):
    return quiet(presets.get("tiny").dynamics_train, **changes)


def losses(out_dir):
    rows = [json.loads(line) for line in (out_dir / "metrics.jsonl").read_text().splitlines()]
    return [
        (r["step"], {k: v for k, v in r["metrics"].items() if k.startswith("losses/")})
        for r in rows
    ]


def test_tiny_overfits_handful_of_trajectories(tmp_path):
    # 12 short trajectories of a square moved by the actions; 3 held out.
    source = TrajectorySource.from_arrays(synthetic.trajectories(12, 24, seed=1))
    train, test = source.split(0.25, seed=0)
    seen = []
    metrics = train_dynamics.train(
        tiny_config(total_steps=60, eval_every=30, tensorboard=True),
        train=train,
        test=test,
        out_dir=tmp_path,
        callback=seen.append,
    )
    initial = seen[0]["metrics"]["losses/test"]
    assert seen[0]["step"] == 0 and seen[-1]["step"] == 60
    assert all(d["total_steps"] == 60 for d in seen)
    # Stated factor: the held-out loss falls at least 8x within 60 steps (observed ~14x).
    assert metrics["losses/test"] < initial / 8, (initial, metrics)
    assert metrics["losses/train"] < seen[1]["metrics"]["losses/train"]
    # outputs: loadable checkpoint with provenance, TensorBoard events, metrics log
    meta = checkpoint.read_meta(tmp_path)
    assert meta["kind"] == "dynamics" and meta["preset"] == "tiny"
    assert meta["data_version"] == train.fingerprint()
    assert meta["code_version"]["package"] == "0.1.0"
    assert meta["train_config"]["loss"]["predictions_length"] == 6
    assert meta["extra"]["finished"] and meta["extra"]["step"] == 60
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    model = checkpoint.load_dynamics(tmp_path)
    assert not model.training
    assert model.config == presets.get("tiny").dynamics


def test_seeded_training_is_reproducible(tmp_path, trajectories):
    train, test = trajectories.split(0.25, seed=0)
    runs = {}
    for name, seed in [("a", 0), ("b", 0), ("c", 1)]:
        cfg = tiny_config(total_steps=4, log_every=1, eval_every=2, eval_windows=4, seed=seed)
        train_dynamics.train(cfg, train=train, test=test, out_dir=tmp_path / name)
        runs[name] = losses(tmp_path / name)
    assert runs["a"] == runs["b"]
    assert runs["a"] != runs["c"]
    wa = checkpoint.load_dynamics(tmp_path / "a").state_dict()
    wb = checkpoint.load_dynamics(tmp_path / "b").state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


CHILD = textwrap.dedent(
    """
    import os, signal, sys
    import torch
    torch.set_num_threads(1)
    from models import train_dynamics, presets
    from models.configs import replace
    from models.data import TrajectorySource
    cfg = replace(presets.get("tiny").dynamics_train, progress=False, tensorboard=True,
                  total_steps=10, log_every=1, eval_every=3, eval_windows=4, checkpoint_every=4)
    train, test = TrajectorySource.from_dir(sys.argv[1]).split(0.25, seed=0)

    def die(progress):
        if progress["step"] == 6:  # two steps after the checkpoint at 4
            os.kill(os.getpid(), signal.SIGKILL)

    train_dynamics.train(cfg, train=train, test=test, out_dir=sys.argv[2], callback=die)
    """
)


@pytest.mark.slow
def test_killed_run_resumes_on_the_same_curve(tmp_path, traj_dir):
    cfg = tiny_config(total_steps=10, log_every=1, eval_every=3, eval_windows=4, checkpoint_every=4)
    train, test = TrajectorySource.from_dir(traj_dir).split(0.25, seed=0)
    train_dynamics.train(cfg, train=train, test=test, out_dir=tmp_path / "straight")

    killed = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    proc = subprocess.run([sys.executable, "-c", CHILD, str(traj_dir), str(killed)], env=env)
    assert proc.returncode == -signal.SIGKILL
    assert torch.load(killed / "train_state.pt", weights_only=False)["step"] == 4
    assert losses(killed)[-1][0] == 6  # it got past the checkpoint before dying

    resumed = []
    train_dynamics.train(cfg, train=train, test=test, out_dir=killed, callback=resumed.append)
    assert resumed[0]["step"] == 5  # continued after the checkpoint, not from scratch
    assert losses(killed) == losses(tmp_path / "straight")  # the same curve, step by step
    a = checkpoint.load_dynamics(killed).state_dict()
    b = checkpoint.load_dynamics(tmp_path / "straight").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_finished_run_is_not_retrained(tmp_path, trajectories):
    cfg = tiny_config(total_steps=2, log_every=1)
    first = train_dynamics.train(cfg, train=trajectories, out_dir=tmp_path)
    again = []
    second = train_dynamics.train(cfg, train=trajectories, out_dir=tmp_path, callback=again.append)
    assert again == [] and second["losses/train"] == first["losses/train"]


def test_decoder_warmup_changes_only_the_decoder(tmp_path, trajectories):
    from models.training import seed_everything

    seed_everything(0)  # as train() does before building the model
    initial = DynamicsModel(presets.get("tiny").dynamics).state_dict()

    def changed(run: str, **changes) -> set[str]:
        cfg = tiny_config(total_steps=2, log_every=1, **changes)
        train_dynamics.train(cfg, train=trajectories, out_dir=tmp_path / run)
        trained = checkpoint.load_dynamics(tmp_path / run).state_dict()
        return {k.split(".")[0] for k in initial if not torch.equal(initial[k], trained[k])}

    assert changed("held", decoder_warmup_steps=2) == {"decoder"}
    everything = {"encoder_resnet", "encoder_lstm", "next_state_lstm", "decoder"}
    assert changed("one_step", decoder_warmup_steps=1) == everything  # step 2 trains them all
    assert changed("off", decoder_warmup_steps=0) == everything


def test_mean_frame_loss_is_the_loss_of_predicting_the_mean():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 7, 72, 96, 3), dtype=np.uint8)
    starts = torch.tensor([[1, 3], [2, 1]])
    offsets = torch.tensor([[[0, 2], [1, 3]], [[0, 1], [3, 2]]])
    mean = rng.uniform(0, 1, (72, 96, 3)).astype(np.float32)
    want = np.mean(
        [
            np.square(frames[b, starts[b, n] + offsets[b, n, k]] / 255.0 - mean).sum()
            for b in range(2)
            for n in range(2)
            for k in range(2)
        ]
    )
    batches = [
        (frames[:1], None, starts[:1], offsets[:1]),
        (frames[1:], None, starts[1:], offsets[1:]),
    ]
    assert train_dynamics.mean_frame_loss(mean, batches) == pytest.approx(want, rel=1e-5)


@pytest.mark.slow
def test_tiny_learns_the_arena_beyond_the_mean_frame(tmp_path):
    # The regression test for the latent collapse (docs/results.md): explorer demonstrations
    # of the real arena; a model whose latent stops depending on the observations sits at or
    # above the mean frame's test loss. Measured on this data (one thread, 300 steps, seeds
    # 0-2 of the training): test loss / mean frame's 0.99-1.15 without the decoder warm-up,
    # 0.48-0.63 with the tiny preset's 50-step one, 0.58-0.65 with 200. Eight demonstrations
    # (two held out) were too few: the ratio with the warm-up ranged 0.70-1.06 with the
    # training seed and the machine's thread count.
    import sim
    from sim.explorer import run_episode

    env = sim.make("cliff-small")
    try:
        for seed in range(16):
            episode = run_episode("cliff-small", seed)
            r = sim.replay("cliff-small", seed, episode.actions[:300], env=env)
            save_trajectory(tmp_path / "demos" / f"d{seed}.npz", r.frames, r.actions)
    finally:
        env.close()
    train, test = TrajectorySource.from_dir(tmp_path / "demos").split(0.25, seed=0)
    m = train_dynamics.train(
        tiny_config(total_steps=300, eval_every=100, eval_windows=32),
        train=train,
        test=test,
        out_dir=tmp_path / "dyn",
    )
    assert m["losses/test"] < 0.8 * m["losses/test_mean_frame"], m
