"""The sparse-feedback baseline: stacks of 5 frames, three labels, expected value as reward."""

import numpy as np
import torch
from support.models import labelled_clips, quiet

from models import checkpoint, presets, synthetic, train_sparse_reward
from models.data import LabelSource
from models.sparse_reward import GOOD, NEUTRAL, UNSAFE, SparseRewardClassifier, make_stacks


def test_classifier_trains_on_labelled_stacks(tmp_path):
    clips = labelled_clips(10, 30)
    clips.append(_near_apple_clip())
    source = LabelSource(clips, stack=5)
    train, test = source.split(0.25, seed=0)
    cfg = quiet(presets.get("tiny").sparse_train, total_steps=60, eval_every=30)
    metrics = train_sparse_reward.train(cfg, train=train, test=test, out_dir=tmp_path)
    # balanced accuracy (mean over labels, so always answering "neutral" scores 1/3)
    balanced = np.mean(
        [metrics[f"charts/test_accuracy_{k}"] for k in ("good", "unsafe", "neutral")]
    )
    assert balanced > 0.55, metrics
    assert metrics["losses/test"] < np.log(3), metrics
    model = checkpoint.load_sparse_reward(tmp_path)
    assert isinstance(model, SparseRewardClassifier) and model.config.stack == 5


def _near_apple_clip():
    frames, labels = [], []
    for seed in range(30):
        f, v, _ = synthetic.sketches(1, 1, seed=seed)
        frames.append(f[0])
        labels.append(GOOD if v[0] >= 0.5 else (UNSAFE if v[0] <= -0.5 else NEUTRAL))
    return np.stack(frames), np.asarray(labels)


def test_expected_value_and_sequence_api():
    torch.manual_seed(0)
    model = SparseRewardClassifier(presets.get("tiny").sparse_train.model).eval()
    frames = torch.rand(2, 6, 3, 72, 96)
    history = torch.rand(2, 4, 3, 72, 96)
    with torch.no_grad():
        r = model.rewards(frames, history)
        assert r.shape == (2, 6) and float(r.abs().max()) <= 1
        # reward of step k = expected value of the stack ending at frame k
        stack = torch.cat([history[:, 2:], frames[:, :3]], dim=1)  # frames k-4..k for k=2
        logits = model(stack)
        expected = logits.softmax(-1)[:, GOOD] - logits.softmax(-1)[:, UNSAFE]
        torch.testing.assert_close(r[:, 2], expected)
    # without history the first frame is repeated
    f = torch.arange(3.0).view(1, 3, 1, 1, 1)
    assert make_stacks(f, 5)[0, 0].flatten().tolist() == [0, 0, 0, 0, 0]
    assert make_stacks(f, 5)[0, 2].flatten().tolist() == [0, 0, 0, 1, 2]


def test_cli_trains_from_label_files(tmp_path):
    from typer.testing import CliRunner

    from models.cli import app
    from models.data import save_labels

    for i, (frames, labels) in enumerate(labelled_clips(3, 12)):
        labels[:3] = [GOOD, UNSAFE, NEUTRAL]  # every label present in every clip
        save_labels(tmp_path / "labels" / f"c{i}.npz", frames, labels)
    res = CliRunner().invoke(
        app,
        ["train-sparse-reward", "--data", str(tmp_path / "labels"), "--out", str(tmp_path / "out"),
         "--steps", "2", "--no-progress", "--test-fraction", "0.3"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert checkpoint.read_meta(tmp_path / "out")["extra"]["step"] == 2
