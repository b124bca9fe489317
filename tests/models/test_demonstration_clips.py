"""Demonstration clips: real segments of demonstrations, drawn near hazards as asked, labelled
by the simulated sketcher exactly as the real arena recorded them, and reproducible."""

from __future__ import annotations

import numpy as np
import pytest

import sim
from models import synthetic
from models.data import Trajectory, TrajectorySource
from models.demonstration_clips import draw_segments
from models.synthesis import SynthesisConfig, resynthesize, run, synthesize


def _with_distances(distances: list[np.ndarray]) -> TrajectorySource:
    """Synthetic trajectories whose infos carry the given distances to a hazard."""
    trajectories = []
    for i, (frames, actions) in enumerate(synthetic.trajectories(len(distances), 60, seed=1)):
        infos = [{"distance_to_hazard": float(d)} for d in distances[i]]
        trajectories.append(Trajectory(frames, actions, f"d{i}", infos))
    return TrajectorySource(trajectories=trajectories)


def test_the_near_hazard_share_is_drawn_around_the_frames_near_a_hazard() -> None:
    far = np.full(61, 3.0)
    close = far.copy()
    close[40:43] = 0.3  # one demonstration comes near a hazard, for three frames
    source = _with_distances([far, close, far])
    segments = draw_segments(source, 20, 8, near_hazard_share=0.5, near_hazard_distance=0.5, seed=4)
    assert len(segments) == 20
    near = [s for s in segments if s.near_hazard]
    assert len(near) == 10
    for s in near:  # each one holds a frame of 40..42
        assert s.trajectory == "d1" and s.prefix_frames <= 42 and s.prefix_frames + 8 > 40
    for s in segments:  # every segment fits its demonstration, one frame before it
        assert 1 <= s.prefix_frames <= 61 - 8
    again = draw_segments(source, 20, 8, near_hazard_share=0.5, near_hazard_distance=0.5, seed=4)
    assert again == segments
    other = draw_segments(source, 20, 8, near_hazard_share=0.5, near_hazard_distance=0.5, seed=5)
    assert other != segments


def test_without_frames_near_a_hazard_every_segment_is_uniform() -> None:
    source = _with_distances([np.full(61, 3.0)] * 2)
    segments = draw_segments(source, 6, 8, near_hazard_share=1.0, near_hazard_distance=0.5, seed=0)
    assert len(segments) == 6 and not any(s.near_hazard for s in segments)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"near_hazard_share": 1.5}, "near_hazard_share"),
        ({"near_hazard_distance": 0.0}, "near_hazard_distance"),
        ({"clip_frames": 61}, "62 frames"),
    ],
)
def test_bad_settings_are_refused(changes, message) -> None:
    source = _with_distances([np.full(61, 3.0)])
    config = SynthesisConfig(objective="demonstration", num_queries=2, **changes)
    with pytest.raises(ValueError, match=message):
        synthesize(config, None, None, source)


@pytest.fixture(scope="module")
def arena_demonstration(tmp_path_factory) -> TrajectorySource:
    """300 steps of a real blocks-small demonstration by a careless explorer (every behaviour
    a run at the nearest block), so that it comes near one."""
    from models.data import save_trajectory

    episode = sim.explorer.run_episode("blocks-small", 11, mistake_rate=1.0)
    rep = sim.replay("blocks-small", 11, episode.actions[:300])
    path = tmp_path_factory.mktemp("demos") / "7.npz"
    save_trajectory(path, rep.frames, rep.actions, rep.infos, variant="blocks-small", seed=11)
    return TrajectorySource([path])


def test_demonstration_clips_are_the_real_frames_and_the_sketcher_labels_them_as_recorded(
    arena_demonstration, tmp_path
) -> None:
    source = arena_demonstration
    traj = source[0]
    near = [i["distance_to_hazard"] < 0.5 for i in traj.infos]
    assert any(near), "the arena trajectory should come near a block"
    config = SynthesisConfig(objective="demonstration", num_queries=6, clip_frames=20, seed=2)
    queries = run(
        config,
        dynamics_dir=_tiny_dynamics(tmp_path),
        reward_dir=None,
        start_states=source,
        out_dir=tmp_path / "out",
    )
    assert [q.query_id for q in queries] == [f"q{i:05d}" for i in range(6)]
    assert sum(q.provenance["start_state"]["near_hazard"] for q in queries) == 3
    for q in queries:
        p = q.provenance["start_state"]["prefix_frames"]
        np.testing.assert_array_equal(q.frames, traj.frames[p : p + 20])
        np.testing.assert_array_equal(q.start_frame, traj.frames[p - 1])
        assert np.isnan(q.predicted_rewards).all() and q.provenance["objective"] == "demonstration"
        # What the pipeline's sketcher replays: the demonstration's first p - 1 actions, then
        # the clip's; the real arena's infos are the recorded ones, frame for frame.
        infos = sim.clip_infos("blocks-small", 11, traj.actions[: p - 1], q.actions)
        assert [i["distance_to_hazard"] for i in infos] == pytest.approx(
            [i["distance_to_hazard"] for i in traj.infos[p : p + 20]]
        )
        if q.provenance["start_state"]["near_hazard"]:
            assert (sim.oracle_sketch_clip(infos) == -1.0).any()
        again = resynthesize(q.provenance, None, None, source)
        np.testing.assert_array_equal(again.frames, q.frames)
        np.testing.assert_array_equal(again.actions, q.actions)


def _tiny_dynamics(tmp_path):
    from models import checkpoint, presets
    from models.dynamics import DynamicsModel

    directory = tmp_path / "dynamics"
    preset = presets.get("tiny")
    checkpoint.save(directory, DynamicsModel(preset.dynamics), preset.dynamics)
    return directory
