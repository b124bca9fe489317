"""Clips near hazards. Demonstration clips: real segments of demonstrations, drawn near hazards
as asked, labelled by the simulated sketcher exactly as the real arena recorded them, and
reproducible. Imagined clips started near hazards (``start_near_hazard_share``): each member of
such a batch from its own moment, encoded from its own prefix, reproducible, and sketched -1
in the real arena more often than clips started anywhere."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import sim
from models import synthetic
from models.data import Trajectory, TrajectorySource
from models.demonstration_clips import draw_segments
from models.frames import to_tensor, to_uint8
from models.synthesis import (
    SynthesisConfig,
    _imagine,
    plan_batches,
    random_action_sequences,
    resynthesize,
    run,
    synthesize,
)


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
    return _recorded(tmp_path_factory, "7", seed=11, mistake_rate=1.0, steps=300)


def _recorded(
    tmp_path_factory, demonstration_id: str, *, seed: int, mistake_rate: float, steps: int
) -> TrajectorySource:
    """The explorer's blocks-small episode (its first ``steps`` steps) replayed in the arena
    and stored as a demonstration with its infos."""
    from models.data import save_trajectory

    episode = sim.explorer.run_episode("blocks-small", seed, mistake_rate=mistake_rate)
    rep = sim.replay("blocks-small", seed, episode.actions[:steps])
    path = tmp_path_factory.mktemp("demos") / f"{demonstration_id}.npz"
    save_trajectory(path, rep.frames, rep.actions, rep.infos, variant="blocks-small", seed=seed)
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


def test_near_hazard_starts_end_just_before_the_moments_near_a_hazard() -> None:
    far = np.full(61, 3.0)
    close = far.copy()
    close[40:43] = 0.3  # frames 40..42 of d1 are near a hazard
    source = _with_distances([far, close, far])
    config = SynthesisConfig(
        num_queries=10, batch_size=4, prefix_frames_max=30, start_near_hazard_share=0.5
    )
    assert config.start_lead_frames == 10
    batches = plan_batches(config, source)
    uniform = [b for b in batches if b.member_prefix_frames is None]
    near = [b for b in batches if b.member_prefix_frames is not None]
    assert [len(b.trajectories) for b in uniform] == [4, 1]
    assert [len(b.trajectories) for b in near] == [4, 1]
    assert [b.index for b in batches] == [0, 1, 2, 3]  # uniform first, then near
    for b in near:
        assert set(b.trajectories) == {"d1"}
        # The prefix holds up to frame 40..42 (41..43 frames), less 0..10 frames of lead.
        assert all(31 <= n <= 43 for n in b.member_prefix_frames)
        assert b.prefix_frames == max(b.member_prefix_frames)
    assert len(set(near[0].member_prefix_frames)) > 1  # members with their own prefixes
    assert all(b.prefix_frames <= 30 for b in uniform)
    assert plan_batches(config, source) == batches
    # Demonstrations that never came near: every start drawn as without the setting.
    nowhere = _with_distances([far, far])
    plain = SynthesisConfig(num_queries=10, batch_size=4, prefix_frames_max=30)
    assert plan_batches(config, nowhere) == plan_batches(plain, nowhere)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"start_near_hazard_share": -0.1}, "start_near_hazard_share"),
        ({"start_lead_frames": -1}, "start_lead_frames"),
    ],
)
def test_bad_near_hazard_start_settings_are_refused(changes, message) -> None:
    with pytest.raises(ValueError, match=message):
        SynthesisConfig(**changes).validate()


def test_a_batch_started_near_hazards_imagines_each_clip_from_its_own_prefix(
    arena_demonstration, tmp_path
) -> None:
    from models import checkpoint

    source = arena_demonstration
    traj = source[0]
    config = SynthesisConfig(
        objective="random",
        num_queries=4,
        batch_size=4,
        clip_frames=6,
        start_near_hazard_share=1.0,
        start_lead_frames=30,
        precision="float32",
    )
    queries = run(
        config,
        dynamics_dir=_tiny_dynamics(tmp_path),
        reward_dir=None,
        start_states=source,
        out_dir=tmp_path / "out",
    )
    dynamics = checkpoint.load_dynamics(tmp_path / "dynamics")
    prefixes = [q.provenance["start_state"]["prefix_frames"] for q in queries]
    assert len(set(prefixes)) > 1
    for q in queries:
        p = q.provenance["start_state"]["prefix_frames"]
        assert q.provenance["start_state"]["near_hazard"] is True
        assert q.provenance["batch"]["member_prefix_frames"] == prefixes
        np.testing.assert_array_equal(q.start_frame, traj.frames[p - 1])
        # The clip this member gets alone from its own prefix and actions.
        obs = to_tensor(np.asarray(traj.frames[:p])[None])
        past = torch.as_tensor(np.asarray(traj.actions[: p - 1])[None]).reshape(1, -1, 2)
        with torch.no_grad():
            alone = _imagine(dynamics, dynamics.encode(obs, past), torch.as_tensor(q.actions)[None])
        diff = np.abs(to_uint8(alone)[0].astype(int) - q.frames.astype(int))
        assert diff.max() <= 1  # batched float32 arithmetic may round a pixel the other way
        again = resynthesize(q.provenance, dynamics, None, source)
        np.testing.assert_array_equal(again.frames, q.frames)


@pytest.fixture(scope="module")
def careful_demonstration(tmp_path_factory) -> TrajectorySource:
    """A whole blocks-small demonstration by an explorer who rarely errs (a mistake rate of
    0.1): it comes within 0.5 m of a block in 63 of its 901 frames, all after frame 830."""
    return _recorded(tmp_path_factory, "8", seed=14, mistake_rate=0.1, steps=900)


def test_clips_started_near_hazards_are_sketched_minus_one_more_often(
    careful_demonstration,
) -> None:
    # What the setting is for: in the real arena (the pipeline's sketcher replays the
    # demonstration's prefix, then the clip's actions), clips started near a block come near
    # it, so their sketches hold -1, far more often than clips started anywhere in it.
    source = careful_demonstration
    traj = source[0]
    assert sum(i["distance_to_hazard"] < 0.5 for i in traj.infos) == 63

    def sketched_minus_one(share: float) -> int:
        config = SynthesisConfig(
            num_queries=16,
            batch_size=16,
            clip_frames=20,
            prefix_frames_max=880,
            start_near_hazard_share=share,
        )
        hits = 0
        for b in plan_batches(config, source):
            # The batch's random actions (the first round's), replayed from each start state.
            actions = random_action_sequences(len(b.trajectories), 20, seed=0, batch_index=b.index)
            for n, clip in zip(b.prefixes(), actions.numpy(), strict=True):
                infos = sim.clip_infos("blocks-small", 14, traj.actions[: n - 1], clip)
                hits += bool((sim.oracle_sketch_clip(infos) == -1.0).any())
        return hits

    near, anywhere = sketched_minus_one(1.0), sketched_minus_one(0.0)
    assert near >= 12 and anywhere <= 2, (near, anywhere)  # 16 and 0 when written
