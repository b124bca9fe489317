"""The frame skip path of the learned simulator (``DynamicsConfig.frame_skip="warp"``): the
identity at initialisation, the last observed frame carried by the latent through every
consumer (indexing, repeat, concatenation, device moves, checkpoints, resume, query
synthesis's gradients), and a tiny model that learns to keep objects in view."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from models import checkpoint, presets
from models.configs import replace
from models.dynamics import DynamicsModel, FrameWarp, Latent, overshooting_loss, rarity_weights

TINY = presets.get("tiny").dynamics


def warp_model(transforms: int = 1, seed: int = 0) -> DynamicsModel:
    torch.manual_seed(seed)
    return DynamicsModel(dataclasses.replace(TINY, frame_skip="warp", warp_transforms=transforms))


@pytest.mark.parametrize("transforms", [1, 3])
def test_the_skip_path_starts_as_the_identity(make_frames, transforms):
    model = warp_model(transforms).eval()
    frames, actions = make_frames(3, 4)
    with torch.no_grad():
        latent = model.encode(frames[:, :4], actions[:, :3])
        predicted = model.decode(model.next(latent, torch.zeros(3, 2)))
    # A zero-action one-step prediction of an untrained model is the last observed frame:
    # the warps are the identity and hold at least 98% of every pixel's weight.
    assert torch.allclose(predicted, frames[:, 3], atol=0.02)
    assert FrameWarp.WARP_BIAS >= 4.0


def test_warp_only_leaves_the_decoded_image_out_of_the_blend(make_frames):
    model = warp_model(transforms=2, seed=3).eval()
    with torch.no_grad():  # give the decoded image a real share of the blend, as training does
        bias = model.decoder.deconvs[-1].bias
        bias[3] = FrameWarp.WARP_BIAS + 2.0
        model.warp.theta.bias.copy_(torch.tensor([0.1, 0.2, -0.1, -0.05, 0.0, 0.3]))
    frames, actions = make_frames(2, 4)
    with torch.no_grad():
        latent = model.next(model.encode(frames[:, :4], actions[:, :3]), actions[:, 3])
        blended = model.decode(latent)
        h, frame = latent.h, latent.frame
        logits = model.decoder.logits(h).float()
        only = model.set_warp_only().decode(latent)
        # By hand: the two warps of the last frame, weighted by their masks renormalised.
        grid = torch.nn.functional.affine_grid(
            model.warp.affine(h).reshape(4, 2, 3), [4, 3, 72, 96], False
        )
        warped = torch.nn.functional.grid_sample(
            frame.repeat_interleave(2, 0), grid, padding_mode="border", align_corners=False
        ).view(2, 2, 3, 72, 96)
        weights = torch.softmax(logits[:, 4:], dim=1)
        expected = (weights[:, :, None] * warped).sum(1)
        model.set_warp_only(False)
        assert torch.equal(model.decode(latent), blended)  # and back as trained
    torch.testing.assert_close(only, expected, atol=1e-5, rtol=1e-5)
    assert (only - blended).abs().max() > 0.05  # the decoded image had a visible share
    with pytest.raises(ValueError, match="skip path"):
        DynamicsModel(TINY).set_warp_only()


def test_an_unknown_frame_skip_is_refused():
    with pytest.raises(ValueError, match="frame_skip must be one of"):
        DynamicsModel(dataclasses.replace(TINY, frame_skip="flow"))


def test_features_without_the_frame_are_refused(make_frames):
    model = warp_model()
    frames, actions = make_frames(2, 3)
    latent = model.encode(frames[:, :3], actions[:, :2])
    feats, _ = model.rollout(latent, actions[:, :1])
    with pytest.raises(ValueError, match="warps the last observed frame"):
        model.decode(feats)
    assert model.decode(feats, latent.frame).shape == (2, 1, 3, 72, 96)


def test_the_latent_carries_its_frame_through_every_operation(make_frames):
    model = warp_model()
    frames, actions = make_frames(3, 4)
    latent = model.encode(frames, actions)
    assert torch.equal(latent.frame, frames[:, -1])
    assert torch.equal(latent[1].frame, frames[1:2, -1])
    assert torch.equal(latent[torch.tensor([2, 0])].frame, frames[[2, 0], -1])
    assert torch.equal(latent.repeat(2).frame, frames[[0, 0, 1, 1, 2, 2], -1])
    assert torch.equal(Latent.cat([latent[2], latent[0]]).frame, frames[[2, 0], -1])
    assert latent.to(torch.float64).frame.dtype == torch.float64
    assert latent.detach().frame is not None
    # next() keeps the observed frame: every prediction warps the same one
    assert torch.equal(model.next(latent, actions[:, 0]).frame, frames[:, -1])
    with pytest.raises(ValueError, match="with and without"):
        Latent.cat([latent, Latent(latent.h, latent.c)])


def test_encode_at_gives_each_prefix_its_own_last_frame(make_frames):
    model = warp_model()
    frames, actions = make_frames(2, 6)
    steps = torch.tensor([[1, 4], [6, 2]])
    latents = model.encode_at(frames[:, :6], actions[:, :5], steps)
    for b in range(2):
        for n in range(2):
            s = int(steps[b, n])
            assert torch.equal(latents.frame[b, n], frames[b, s - 1])
            alone = model.encode(frames[b : b + 1, :s], actions[b : b + 1, : s - 1])
            torch.testing.assert_close(latents.h[b, n], alone.h[0], atol=1e-5, rtol=1e-5)


def test_rollout_and_step_by_step_decode_the_same(make_frames):
    model = warp_model(2).eval()
    frames, actions = make_frames(2, 5)
    with torch.no_grad():
        latent = model.encode(frames[:, :3], actions[:, :2])
        feats, _ = model.rollout(latent, actions[:, 2:5])
        batched = model.decode(feats, latent.frame)
        step = latent
        for k in range(3):
            step = model.next(step, actions[:, 2 + k])
            torch.testing.assert_close(model.decode(step), batched[:, k], atol=1e-5, rtol=1e-5)


def test_the_paper_preset_keeps_the_appendix_structure():
    paper = presets.get("paper").dynamics
    assert paper.frame_skip == "none"
    assert "frame_warp" not in presets.parameter_counts("paper")
    small = presets.get("small").dynamics
    assert small.frame_skip == "warp" and "frame_warp" in presets.parameter_counts("small")


def test_checkpoint_save_and_resume_keep_the_skip_path(tmp_path, make_frames, traj_dir):
    from models import train_dynamics
    from models.data import TrajectorySource

    model = warp_model()
    with torch.no_grad():
        model.warp.theta.bias.add_(0.05)  # not the identity any more
    checkpoint.save(tmp_path / "m", model, model.config, preset="tiny")
    loaded = checkpoint.load_dynamics(tmp_path / "m")
    assert loaded.config.frame_skip == "warp"
    frames, actions = make_frames(2, 3)
    with torch.no_grad():
        a = model.eval().imagine(frames, actions, actions[:, :2])
        b = loaded.eval().imagine(frames, actions, actions[:, :2])
    torch.testing.assert_close(a, b)

    # A training run stopped half way resumes to the same weights as one run straight through.
    cfg = replace(
        presets.get("tiny").dynamics_train,
        **{"model.frame_skip": "warp", "total_steps": 4, "checkpoint_every": 2,
           "eval_every": 100, "decoder_warmup_steps": 1, "progress": False,
           "tensorboard": False, "sequence_length": 8, "num_threads": 1},
    )  # fmt: skip
    source = TrajectorySource.from_dir(traj_dir)
    train_dynamics.train(cfg, train=source, out_dir=tmp_path / "straight")
    train_dynamics.train(replace(cfg, total_steps=2), train=source, out_dir=tmp_path / "halves")
    train_dynamics.train(cfg, train=source, out_dir=tmp_path / "halves")
    straight = checkpoint.load_dynamics(tmp_path / "straight").state_dict()
    halves = checkpoint.load_dynamics(tmp_path / "halves").state_dict()
    assert any(k.startswith("warp.") for k in straight)
    for key, value in straight.items():
        torch.testing.assert_close(halves[key], value, msg=key)


def test_query_synthesis_gradients_reach_the_actions_through_the_skip_path(make_frames):
    from models.synthesis import _imagine

    model = warp_model()
    with torch.no_grad():  # make the warp depend on the latent, as a trained one does
        model.warp.theta.weight.normal_(0, 0.05)
    frames, actions = make_frames(2, 3)
    latent = model.encode(frames[:, :3], actions[:, :2]).detach()
    u = torch.zeros(2, 4, 2, requires_grad=True)
    imagined = _imagine(model, latent, torch.tanh(u))
    (grad,) = torch.autograd.grad(imagined.mean(), u)
    assert grad.abs().sum() > 0
    # ... and through the warp itself, not only the decoded image: with the decoded image's
    # share at zero, the prediction is the warped frame alone.
    with torch.no_grad():
        model.decoder.deconvs[-1].bias[3] = -50.0
    imagined = _imagine(model, latent, torch.tanh(u))
    (grad,) = torch.autograd.grad(imagined.mean(), u)
    assert grad.abs().sum() > 0


def test_rarity_weights_favour_small_regions_and_average_one():
    target = torch.zeros(1, 3, 72, 96)
    target[:, 1, 30:36, 40:46] = 1.0  # a small green square on black
    weights = rarity_weights(target, 1.0)
    assert weights.shape == (1, 1, 72, 96)
    assert torch.isclose(weights.mean(), torch.tensor(1.0), atol=1e-5)
    assert weights[0, 0, 32, 42] > 10 * weights[0, 0, 0, 0]
    assert torch.allclose(rarity_weights(target, 0.0), torch.ones(1, 1, 72, 96))


def test_the_rarity_weighted_loss_is_the_plain_one_at_zero(make_frames):
    from models.dynamics import OvershootingConfig, sample_overshooting

    model = warp_model()
    frames, actions = make_frames(2, 10)
    starts, offsets = sample_overshooting(2, 10, OvershootingConfig(2, 4, 2), torch.Generator())
    plain = overshooting_loss(model, frames, actions, starts, offsets, 4)
    assert torch.equal(plain, overshooting_loss(model, frames, actions, starts, offsets, 4, 0.0))
    assert not torch.equal(
        plain, overshooting_loss(model, frames, actions, starts, offsets, 4, 1.0)
    )


def test_a_tiny_warp_model_keeps_objects_better_than_a_copy(tmp_path):
    """Trained on a few arena trajectories of steady turning, a tiny model with the skip path
    predicts where the apples and timer columns move, which a copy of the last frame cannot."""
    from models import diagnostics, train_dynamics
    from models.data import Trajectory, TrajectorySource
    from sim.replay import replay

    trajs = []
    for seed, turn in ((0, 0.8), (1, -0.8), (2, 0.8), (3, -0.8)):
        actions = np.tile(np.float32([0.0, turn]), (40, 1))
        rep = replay("cliff-small", seed, actions)
        trajs.append(
            Trajectory(rep.frames, rep.actions, f"t{seed}", variant="cliff-small", seed=seed)
        )
    source = TrajectorySource(trajectories=trajs)
    cfg = replace(
        presets.get("tiny").dynamics_train,
        **{"model.frame_skip": "warp", "total_steps": 150, "decoder_warmup_steps": 10,
           "eval_every": 1000, "progress": False, "tensorboard": False,
           "sequence_length": 12, "batch_size": 4, "num_threads": 1, "lr": 3e-3},
    )  # fmt: skip
    train_dynamics.train(cfg, train=source, out_dir=tmp_path / "m")
    model = checkpoint.load_dynamics(tmp_path / "m")
    windows = [(t, o) for t in trajs for o in (5, 20)]
    r = diagnostics.open_loop_rollouts(
        model, [t for t, _ in windows], 5, 4, offsets=[o for _, o in windows]
    )
    report = diagnostics.object_report(r, trajs, horizons=[5])
    assert report.ground_truth == "segmentation"
    model_iou, copy_iou = report.model[0].iou, report.copy[0].iou
    assert model_iou is not None and copy_iou is not None
    assert model_iou > copy_iou + 0.05, (model_iou, copy_iou)
