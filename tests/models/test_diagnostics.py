"""Open-loop rollouts (PNG strip, H.264 MP4, MSE vs horizon) and the reward report files."""

import json

import av
import numpy as np
import torch
from PIL import Image
from typer.testing import CliRunner

from models import checkpoint, diagnostics, presets
from models.cli import app
from models.data import TrajectorySource, save_sketches
from models.dynamics import DynamicsModel


def test_rollout_outputs(tmp_path, trajectories):
    torch.manual_seed(0)
    model = DynamicsModel(presets.get("tiny").dynamics)
    trajs = [trajectories[i] for i in range(3)]
    r = diagnostics.open_loop_rollouts(model, trajs, horizon=10, context=3)
    assert r.ground_truth.shape == r.predicted.shape == (3, 11, 72, 96, 3)
    # step 0 is the last observed frame in both rows; truth is the recorded future
    np.testing.assert_array_equal(r.ground_truth[:, 0], r.predicted[:, 0])
    np.testing.assert_array_equal(r.ground_truth[1, 1:], trajs[1].frames[3:13])
    assert r.mse_per_step.shape == (10,) and (r.mse_per_step > 0).all()

    strip = Image.open(diagnostics.save_rollout_strip(r, tmp_path / "strip.png", every=2))
    assert strip.size == (96 * 6, 3 * 2 * 72 + 2 * 4)  # 6 columns, 3 pairs of rows, 2 gaps

    video = diagnostics.save_rollout_video(r, tmp_path / "rollout.mp4", fps=10)
    with av.open(str(video)) as c:
        stream = c.streams.video[0]
        assert stream.codec_context.name == "h264"
        assert stream.codec_context.pix_fmt == "yuv420p"
        assert (stream.width, stream.height) == (3 * 96, 2 * 72)
        assert sum(1 for _ in c.decode(stream)) == 11

    data = diagnostics.save_mse_curve(r, tmp_path / "mse.json", tmp_path / "mse.png")
    assert data["horizon"] == list(range(1, 11)) and len(data["sse_per_frame"]) == 10
    assert (tmp_path / "mse.png").stat().st_size > 0


def test_odd_video_sizes_are_padded(tmp_path):
    path = diagnostics.save_video(np.zeros((3, 71, 95, 3), np.uint8), tmp_path / "odd.mp4")
    with av.open(str(path)) as c:
        assert (c.streams.video[0].width, c.streams.video[0].height) == (96, 72)


def test_cli_rollouts_and_reward_report(tmp_path, traj_dir, sketches):
    torch.manual_seed(0)
    cfg = presets.get("tiny").dynamics
    checkpoint.save(tmp_path / "dyn", DynamicsModel(cfg), cfg, preset="tiny")
    runner = CliRunner()
    res = runner.invoke(
        app,
        ["rollouts", "--checkpoint", str(tmp_path / "dyn"), "--data", str(traj_dir),
         "--out", str(tmp_path / "ro"), "--horizon", "8", "--count", "5", "--context", "4",
         "--test-fraction", "0.25"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert {p.name for p in (tmp_path / "ro").iterdir()} == {
        "strip.png",
        "rollout.mp4",
        "mse.json",
        "mse.png",
        "rollouts.npz",
        "objects.json",
        "objects.md",
    }
    with np.load(tmp_path / "ro" / "rollouts.npz") as z:
        assert (z["observed"].shape, z["observed"].dtype) == ((5, 4, 72, 96, 3), np.uint8)
        assert (z["real"].shape, z["real"].dtype) == ((5, 8, 72, 96, 3), np.uint8)
        assert (z["predicted"].shape, z["predicted"].dtype) == ((5, 8, 72, 96, 3), np.uint8)
        assert (z["actions"].shape, z["actions"].dtype) == ((5, 8, 2), np.float32)
        # The documented alignment: real[:, k] is the recorded frame k+1 steps after the
        # last observed one, reached by actions[:, k].
        source = {t.id: t for t in (TrajectorySource.from_dir(traj_dir)[i] for i in range(12))}
        for i, (tid, offset) in enumerate(zip(z["trajectory_ids"], z["offsets"], strict=True)):
            t = source[str(tid)]
            np.testing.assert_array_equal(z["observed"][i], t.frames[offset : offset + 4])
            np.testing.assert_array_equal(z["real"][i], t.frames[offset + 4 : offset + 12])
            np.testing.assert_array_equal(z["actions"][i], t.actions[offset + 3 : offset + 11])
    objects = json.loads((tmp_path / "ro" / "objects.json").read_text())
    # Synthetic trajectories name no arena: the detector stands in for the segmentation.
    assert objects["ground_truth"] == "detector" and objects["horizons"] == [1, 5]
    assert "object IoU" in (tmp_path / "ro" / "objects.md").read_text()

    save_sketches(
        tmp_path / "sk" / "all.npz", sketches.frames, sketches.values, sketches.sketch_ids
    )
    res = runner.invoke(
        app,
        ["train-reward", "--preset", "tiny", "--data", str(tmp_path / "sk"), "--out",
         str(tmp_path / "rw"), "--steps", "2", "--seeds", "2", "--no-progress"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    res = runner.invoke(
        app,
        ["reward-report", "--checkpoint", str(tmp_path / "rw"), "--data", str(tmp_path / "sk"),
         "--out", str(tmp_path / "rep")],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    ranking = json.loads((tmp_path / "rep" / "ranking.json").read_text())
    assert {r["sketch_id"] for r in ranking} == set(sketches.sketch_ids)
    losses = json.loads((tmp_path / "rep" / "group_losses.json").read_text())
    assert set(losses["groups"]) == {"apple", "hazard", "neither"}
    points = json.loads((tmp_path / "rep" / "scatter.json").read_text())
    assert points and {"value", "predicted", "std", "group", "sketch_id"} <= set(points[0])
    assert (tmp_path / "rep" / "scatter.png").exists()


def test_segment_rollouts_masks_every_context_frame_from_the_arena() -> None:
    from models.data import Trajectory
    from sim import explorer
    from sim.replay import replay
    from sim.segmentation import segment_trajectory

    episode = explorer.run_episode("cliff-small", 3)
    rep = replay("cliff-small", 3, episode.actions[:40])
    traj = Trajectory(
        id="t",
        frames=rep.frames,
        actions=rep.actions,
        infos=rep.infos,
        variant="cliff-small",
        seed=3,
    )
    offset, context, k = 5, 4, 6
    last = offset + context - 1
    rollouts = diagnostics.Rollouts(
        ground_truth=rep.frames[None, last : last + k + 1],
        predicted=rep.frames[None, last : last + k + 1],
        mse_per_step=np.zeros(k),
        trajectory_ids=["t"],
        observed=rep.frames[None, offset : last + 1],
        actions=rep.actions[None, last : last + k],
        offsets=[offset],
    )
    real_cls, obs_cls, real_ins, obs_ins, ctx_ins = diagnostics.segment_rollouts(
        rollouts, {"t": traj}
    )
    truth = segment_trajectory("cliff-small", 3, episode.actions[:40], frames=False).segmentation
    assert ctx_ins.shape == (1, context, 72, 96)
    np.testing.assert_array_equal(ctx_ins[0], truth.object_instances()[offset : last + 1])
    np.testing.assert_array_equal(obs_ins[0], truth.instances[last])
    np.testing.assert_array_equal(real_cls[0], truth.classes[last + 1 : last + k + 1])
