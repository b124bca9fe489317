"""Stored trajectories, sketches and labels; splits; the balanced sampler."""

import numpy as np
import pytest

from models import synthetic
from models.data import (
    GROUP_PROPORTIONS,
    BalancedSampler,
    LabelSource,
    SketchSource,
    TrajectorySource,
    group_of,
    load_trajectory,
    save_labels,
    save_sketches,
    save_trajectory,
)


def test_trajectory_npz_round_trip(tmp_path):
    frames, actions = synthetic.trajectories(1, 5)[0]
    path = save_trajectory(tmp_path / "a.npz", frames, actions, [{"apple": False}] * 5)
    t = load_trajectory(path)
    np.testing.assert_array_equal(t.frames, frames)
    np.testing.assert_array_equal(t.actions, actions)
    assert t.id == "a" and t.steps == 5 and t.infos == [{"apple": False}] * 5
    with np.load(path) as z:
        assert z["frames"].dtype == np.uint8 and z["frames"].shape == (6, 72, 96, 3)
        assert z["actions"].dtype == np.float32 and z["actions"].shape == (5, 2)


def test_trajectory_convention_is_enforced():
    frames, actions = synthetic.trajectories(1, 5)[0]
    with pytest.raises(ValueError, match="T steps = T\\+1 frames"):
        TrajectorySource.from_arrays([(frames, actions[:4])])


def test_split_by_trajectory_is_deterministic(trajectories):
    train, test = trajectories.split(0.25, seed=3)
    train2, test2 = trajectories.split(0.25, seed=3)
    assert train.ids == train2.ids and test.ids == test2.ids
    assert len(test) == 3 and len(train) == 9
    assert not set(train.ids) & set(test.ids)
    assert set(train.ids) | set(test.ids) == set(trajectories.ids)
    assert trajectories.split(0.25, seed=4)[1].ids != test.ids


def test_windows(trajectories, rng):
    frames, actions = trajectories.sample_windows(16, 10, rng)
    assert frames.shape == (16, 11, 72, 96, 3) and actions.shape == (16, 10, 2)
    # each window is a contiguous piece of some trajectory, frames and actions aligned
    for f, a in zip(frames, actions, strict=True):
        hits = []
        for i in range(len(trajectories)):
            t = trajectories[i]
            for o in range(t.steps - 10 + 1):
                if np.array_equal(t.frames[o], f[0]) and np.array_equal(t.actions[o : o + 10], a):
                    hits.append((i, o))
        assert hits and any(np.array_equal(trajectories[i].frames[o : o + 11], f) for i, o in hits)
    with pytest.raises(ValueError, match="lower sequence_length"):
        trajectories.sample_windows(1, 100, rng)


def test_groups_match_the_appendix():
    values = np.array([1.0, 0.7, 0.69, -0.49, -0.5, -1.0, 0.0])
    assert group_of(values).tolist() == [0, 0, 2, 2, 1, 1, 2]


def test_sketch_files_and_split_within_groups(tmp_path, sketches):
    save_sketches(
        tmp_path / "s1.npz", sketches.frames[:100], sketches.values[:100], sketches.sketch_ids[:100]
    )
    save_sketches(tmp_path / "s2.npz", sketches.frames[100:120], sketches.values[100:120])
    pooled = SketchSource.from_dir(tmp_path)
    assert len(pooled) == 120
    assert set(pooled.sketch_ids[100:]) == {"s2"}  # default id: the file stem
    train, test = sketches.split(0.2, seed=0)
    for g in range(3):
        n = int((sketches.groups == g).sum())
        assert abs(int((test.groups == g).sum()) - 0.2 * n) <= 1
        assert (test.groups == g).any() and (train.groups == g).any()
    assert len(train) + len(test) == len(sketches)


def test_balanced_sampler_proportions(rng):
    # 5% apples, 10% hazards: badly imbalanced, as with random trajectories
    groups = np.array([0] * 50 + [1] * 100 + [2] * 850)
    sampler = BalancedSampler(groups, 64, GROUP_PROPORTIONS)
    assert sampler.counts.tolist() == [26, 19, 19]
    drawn = np.concatenate([groups[sampler.sample(rng)] for _ in range(200)])
    shares = np.bincount(drawn, minlength=3) / len(drawn)
    np.testing.assert_allclose(shares, [0.4, 0.3, 0.3], atol=0.01)
    # an empty group's share goes to the others in proportion
    empty = BalancedSampler(np.array([1] * 10 + [2] * 10), 60)
    assert empty.counts.tolist() == [0, 30, 30]


def test_labels_stacks_and_split(tmp_path):
    frames, _, _ = synthetic.trajectory(20, 0)
    labels = np.full(21, 2, np.int8)
    labels[[5, 6]] = 0
    labels[[10, 11, 12]] = 1
    labels[0] = -1
    save_labels(tmp_path / "c.npz", frames, labels)
    src = LabelSource.from_dir(tmp_path, stack=5)
    assert len(src) == 20
    stacks = src.stacks(np.arange(len(src)))
    assert stacks.shape == (20, 5, 72, 96, 3)
    # item for frame 1: frames 0,0,0,0,1 (first frame repeated before the clip starts)
    first = int(np.flatnonzero(src.items[:, 1] == 1)[0])
    np.testing.assert_array_equal(stacks[first], frames[[0, 0, 0, 0, 1]])
    train, test = src.split(0.34, seed=0)
    assert set(test.labels.tolist()) == {0, 1, 2}
    assert len(train) + len(test) == len(src)


def test_bounded_cache_keeps_the_most_recent(traj_dir):
    src = TrajectorySource.from_dir(traj_dir)
    small = TrajectorySource(src._paths, cache=2)
    for i in (0, 1, 0, 2):
        small[i]
    assert list(small._cache) == [0, 2]
    np.testing.assert_array_equal(small[1].frames, src[1].frames)


def test_cache_holds_at_most_its_byte_budget(traj_dir):
    src = TrajectorySource.from_dir(traj_dir)
    one = src[0].frames.nbytes + src[0].actions.nbytes
    assert all(t.frames.nbytes + t.actions.nbytes == one for t in (src[1], src[2]))
    small = TrajectorySource.from_dir(traj_dir, cache_bytes=2 * one)
    for i in (0, 1, 0, 2):
        small[i]
    assert list(small._cache) == [0, 2]
    assert small.cached_bytes == 2 * one
    # what a dropped trajectory is read back as is the same data
    np.testing.assert_array_equal(small[1].frames, src[1].frames)
    assert small.cached_bytes <= 2 * one
    # a split keeps the budget and shares what is loaded
    loaded = set(small._cache)
    train, test = small.split(0.34, seed=0)
    assert train._cache_bytes_max == test._cache_bytes_max == 2 * one
    assert train.cached_bytes <= 2 * one and test.cached_bytes <= 2 * one
    # each loaded trajectory went to the subset that holds it, without reading its file again
    shared = {train.ids[j] for j in train._cache} | {test.ids[j] for j in test._cache}
    assert shared == {small.ids[i] for i in loaded}


def test_cache_smaller_than_one_trajectory_keeps_nothing(traj_dir):
    none = TrajectorySource.from_dir(traj_dir, cache_bytes=10)
    assert none[0].frames.shape[1:] == (72, 96, 3)
    assert none.cached_bytes == 0 and len(none._cache) == 0
    with pytest.raises(ValueError, match="cache_bytes"):
        TrajectorySource.from_dir(traj_dir, cache_bytes=-1)
