"""Datasets over stored trajectories, reward sketches and sparse labels (no backend imports).

The backend's export and its job runner write exactly these files; :func:`save_trajectory`,
:func:`save_sketches` and :func:`save_labels` write them too.

Trajectory file (``.npz``, one trajectory per file; the file stem is its id)::

    frames      uint8   (T+1, 72, 96, 3)  frames[0] is the reset observation
    actions     float32 (T, 2)            in [-1, 1]; actions[t] takes frames[t] to frames[t+1]
    infos_json  str, 0-d (optional)       JSON list of info dicts from the sim (sim.replay
                                          gives T+1: infos[0] from reset); not checked
    variant     str, 0-d (optional)       the arena variant, e.g. "cliff-small"
    seed        int64, 0-d (optional)     the reset seed: with the variant and the actions
                                          the arena replays the trajectory (sim.replay), e.g.
                                          for ground-truth object masks (sim.segmentation)

Sketch file (``.npz``, any number of sketched timesteps, e.g. one sketch or a whole export)::

    frames      uint8   (N, 72, 96, 3)    the frame shown when the value was drawn
    values      float32 (N,)              sketched reward in [-1, 1]
    sketch_ids  str or int (N,) (optional) which sketch each timestep came from; default: the
                                          file stem (used to rank sketches by training loss)

Label file for the sparse-feedback baseline (``.npz``, one clip of consecutive frames)::

    frames      uint8   (N, 72, 96, 3)    consecutive frames of one clip
    labels      int8    (N,)              0 good, 1 unsafe, 2 neutral, -1 unlabelled

Splits are deterministic functions of a seed: trajectories are split whole (by trajectory);
sketched timesteps and labels are split within each group (the paper's test split), so the
rare "close to apple" situations appear in both halves.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.vocabulary import FRAME_HWC

GROUPS = ("apple", "hazard", "neither")
"""Sketch groups of the appendix: close to apple, close to hazard, close to neither."""
APPLE_MIN = 0.7
"""Sketched values >= this are "close to apple" (appendix: 0.7 to 1.0)."""
HAZARD_MAX = -0.5
"""Sketched values <= this are "close to hazard" (appendix: -1.0 to -0.5)."""
GROUP_PROPORTIONS = (0.4, 0.3, 0.3)
"""Share of each balanced batch drawn from apple / hazard / neither (appendix)."""
DEFAULT_CACHE_BYTES = 8 * 2**30
"""Memory a :class:`TrajectorySource` keeps loaded trajectories in by default (8 GiB: about
430 paper-length episodes of 900 steps; 15,000 of them, the paper's data, are 280 GB)."""


def _check_frames(frames: np.ndarray, what: str) -> None:
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[1:] != FRAME_HWC:
        raise ValueError(
            f"{what}: frames must be uint8 (N, {', '.join(map(str, FRAME_HWC))}), got "
            f"{frames.dtype} {frames.shape}"
        )


# -- trajectories -------------------------------------------------------------------------------


@dataclass
class Trajectory:
    """One stored trajectory: a demonstration, as the service calls it
    (``backend.store.demonstrations``; exported by ``backend.exports``)."""

    frames: np.ndarray
    """uint8 (T+1, 72, 96, 3)."""
    actions: np.ndarray
    """float32 (T, 2)."""
    id: str = ""
    """Identifier (the file stem for files)."""
    infos: list | None = None
    """Per-step info dicts, if stored."""
    variant: str | None = None
    """Arena variant it was recorded in, if stored."""
    seed: int | None = None
    """The arena's reset seed, if stored."""

    def __post_init__(self) -> None:
        self.actions = np.asarray(self.actions, dtype=np.float32)
        _check_frames(self.frames, f"trajectory {self.id!r}")
        if self.actions.shape != (len(self.frames) - 1, 2):
            raise ValueError(
                f"trajectory {self.id!r}: {len(self.frames)} frames need actions of shape "
                f"({len(self.frames) - 1}, 2) (T steps = T+1 frames), got {self.actions.shape}"
            )

    @property
    def steps(self) -> int:
        """Number of actions T."""
        return len(self.actions)


def save_trajectory(
    path: str | Path,
    frames: np.ndarray,
    actions: np.ndarray,
    infos: list | None = None,
    *,
    variant: str | None = None,
    seed: int | None = None,
) -> Path:
    """Write one trajectory file in the schema above (compressed)."""
    traj = Trajectory(np.asarray(frames), actions, Path(path).stem, infos)
    arrays = {"frames": traj.frames, "actions": traj.actions}
    if infos is not None:
        arrays["infos_json"] = np.array(json.dumps(infos))
    if variant is not None:
        arrays["variant"] = np.array(variant)
    if seed is not None:
        arrays["seed"] = np.array(int(seed), dtype=np.int64)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


def load_trajectory(path: str | Path) -> Trajectory:
    """Read one trajectory file."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        infos = json.loads(str(z["infos_json"])) if "infos_json" in z.files else None
        variant = str(z["variant"]) if "variant" in z.files else None
        seed = int(z["seed"]) if "seed" in z.files else None
        return Trajectory(z["frames"], z["actions"], path.stem, infos, variant, seed)


def _nbytes(traj: Trajectory) -> int:
    return int(traj.frames.nbytes + traj.actions.nbytes)


class TrajectorySource:
    """A list of trajectories, from ``.npz`` files (loaded lazily, cached) or from memory."""

    def __init__(
        self,
        paths: Sequence[str | Path] = (),
        *,
        trajectories: Sequence[Trajectory] | None = None,
        cache: bool | int = True,
        cache_bytes: int | None = DEFAULT_CACHE_BYTES,
    ) -> None:
        """``cache``: keep loaded files in memory (True: yes; an int: at most that many;
        False: read a file on every access). ``cache_bytes``: at most this much memory of
        frames and actions in the cache (None: no limit). Past either bound the least
        recently used trajectory is dropped first; one larger than ``cache_bytes`` on its own
        is read but not kept."""
        self._paths = [Path(p) for p in paths]
        self._memory = list(trajectories) if trajectories is not None else None
        if self._memory is not None and self._paths:
            raise ValueError("give either paths or trajectories, not both")
        if cache_bytes is not None and cache_bytes < 0:
            raise ValueError(f"cache_bytes must be >= 0 or None, got {cache_bytes}")
        self._cache: OrderedDict[int, Trajectory] | None = OrderedDict() if cache else None
        self._cache_size = None if cache is True else int(cache)
        self._cache_bytes_max = cache_bytes
        self._cache_bytes = 0
        self._steps: list[int] | None = None

    @classmethod
    def from_dir(
        cls,
        directory: str | Path,
        pattern: str = "*.npz",
        *,
        cache: bool | int = True,
        cache_bytes: int | None = DEFAULT_CACHE_BYTES,
    ) -> TrajectorySource:
        """All trajectory files in a directory, sorted by name (cache as in ``__init__``)."""
        paths = sorted(Path(directory).glob(pattern))
        if not paths:
            raise FileNotFoundError(f"no {pattern} trajectory files in {directory}")
        return cls(paths, cache=cache, cache_bytes=cache_bytes)

    @classmethod
    def from_arrays(cls, items: Sequence[tuple[np.ndarray, np.ndarray]]) -> TrajectorySource:
        """In-memory trajectories from ``(frames, actions)`` pairs (ids "0", "1", ...)."""
        return cls(trajectories=[Trajectory(f, a, str(i)) for i, (f, a) in enumerate(items)])

    def __len__(self) -> int:
        return len(self._memory) if self._memory is not None else len(self._paths)

    def __getitem__(self, i: int) -> Trajectory:
        if self._memory is not None:
            return self._memory[i]
        if self._cache is not None and i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        traj = load_trajectory(self._paths[i])
        if self._cache is not None:
            self._keep(i, traj)
        return traj

    @property
    def cached_bytes(self) -> int:
        """Memory held by the cache's frames and actions."""
        return self._cache_bytes

    def _keep(self, i: int, traj: Trajectory) -> None:
        assert self._cache is not None
        size = _nbytes(traj)
        if self._cache_bytes_max is not None and size > self._cache_bytes_max:
            return
        self._cache[i] = traj
        self._cache_bytes += size
        while self._cache and (
            (self._cache_size is not None and len(self._cache) > self._cache_size)
            or (self._cache_bytes_max is not None and self._cache_bytes > self._cache_bytes_max)
        ):
            _, dropped = self._cache.popitem(last=False)
            self._cache_bytes -= _nbytes(dropped)

    @property
    def ids(self) -> list[str]:
        """Trajectory ids in order."""
        if self._memory is not None:
            return [t.id for t in self._memory]
        return [p.stem for p in self._paths]

    def steps(self) -> list[int]:
        """Number of steps of every trajectory (reads only the actions of files)."""
        if self._steps is None:
            if self._memory is not None:
                self._steps = [t.steps for t in self._memory]
            else:
                self._steps = []
                for p in self._paths:
                    with np.load(p, allow_pickle=False) as z:
                        self._steps.append(len(z["actions"]))
        return self._steps

    def subset(self, indices: Sequence[int]) -> TrajectorySource:
        """The trajectories at ``indices``."""
        if self._memory is not None:
            return TrajectorySource(trajectories=[self._memory[i] for i in indices])
        cache: bool | int = self._cache is not None
        if self._cache is not None and self._cache_size is not None:
            cache = self._cache_size
        sub = TrajectorySource(
            [self._paths[i] for i in indices], cache=cache, cache_bytes=self._cache_bytes_max
        )
        if self._cache is not None and sub._cache is not None:
            # Share the loaded trajectories rather than reading the files again.
            for j, i in enumerate(indices):
                if i in self._cache:
                    sub._keep(j, self._cache[i])
        return sub

    def split(self, test_fraction: float, seed: int) -> tuple[TrajectorySource, TrajectorySource]:
        """Deterministic split by whole trajectories: (train, test); test gets at least one
        trajectory when ``test_fraction > 0`` and there are two or more."""
        n = len(self)
        order = np.random.default_rng(seed).permutation(n)
        n_test = int(round(n * test_fraction))
        if test_fraction > 0 and n >= 2:
            n_test = min(max(n_test, 1), n - 1)
        test, train = sorted(order[:n_test].tolist()), sorted(order[n_test:].tolist())
        return self.subset(train), self.subset(test)

    def fingerprint(self) -> str:
        """A short data version: hash of ids and sizes (files) or contents (memory)."""
        h = hashlib.sha256()
        if self._memory is not None:
            for t in self._memory:
                h.update(t.id.encode())
                h.update(t.frames.tobytes())
                h.update(t.actions.tobytes())
        else:
            for p in self._paths:
                h.update(f"{p.name}:{p.stat().st_size};".encode())
        return h.hexdigest()[:16]

    def sample_windows(
        self, batch_size: int, steps: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """Random windows of ``steps`` steps, uniform over all such windows in the data.

        -> frames uint8 (B, steps+1, 72, 96, 3), actions float32 (B, steps, 2).
        """
        lengths = np.asarray(self.steps())
        counts = np.maximum(lengths - steps + 1, 0)
        if counts.sum() == 0:
            raise ValueError(
                f"no trajectory has {steps} steps (longest: {lengths.max() if len(lengths) else 0}"
                f"); lower sequence_length or record longer trajectories"
            )
        flat = rng.integers(0, counts.sum(), size=batch_size)
        which = np.searchsorted(np.cumsum(counts), flat, side="right")
        offsets = flat - (np.cumsum(counts) - counts)[which]
        frames = np.empty((batch_size, steps + 1, *FRAME_HWC), np.uint8)
        actions = np.empty((batch_size, steps, 2), np.float32)
        for b, (i, o) in enumerate(zip(which, offsets, strict=True)):
            t = self[int(i)]
            frames[b] = t.frames[o : o + steps + 1]
            actions[b] = t.actions[o : o + steps]
        return frames, actions


# -- sketches -----------------------------------------------------------------------------------


def group_of(values: np.ndarray) -> np.ndarray:
    """Group index (0 apple, 1 hazard, 2 neither) of each sketched value."""
    values = np.asarray(values)
    return np.where(values >= APPLE_MIN, 0, np.where(values <= HAZARD_MAX, 1, 2)).astype(np.int64)


def split_within_groups(
    groups: np.ndarray, test_fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Indices (train, test), each group split separately with the same fraction."""
    rng = np.random.default_rng(seed)
    train, test = [], []
    for g in np.unique(groups):
        idx = np.flatnonzero(groups == g)
        idx = idx[rng.permutation(len(idx))]
        n_test = int(round(len(idx) * test_fraction))
        if test_fraction > 0 and len(idx) >= 2:
            n_test = min(max(n_test, 1), len(idx) - 1)
        test.append(idx[:n_test])
        train.append(idx[n_test:])
    return np.sort(np.concatenate(train or [[]])).astype(np.int64), np.sort(
        np.concatenate(test or [[]])
    ).astype(np.int64)


def save_sketches(
    path: str | Path,
    frames: np.ndarray,
    values: np.ndarray,
    sketch_ids: Sequence[str] | np.ndarray | None = None,
) -> Path:
    """Write one sketch file in the schema above."""
    frames = np.asarray(frames)
    values = np.asarray(values, np.float32)
    _check_frames(frames, str(path))
    if values.shape != (len(frames),):
        raise ValueError(f"{path}: values must be ({len(frames)},), got {values.shape}")
    arrays = {"frames": frames, "values": values}
    if sketch_ids is not None:
        arrays["sketch_ids"] = np.asarray([str(s) for s in sketch_ids])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


class SketchSource:
    """All sketched timesteps pooled: frames, values, sketch ids, groups (in memory)."""

    def __init__(self, frames: np.ndarray, values: np.ndarray, sketch_ids: Sequence[str]) -> None:
        _check_frames(frames, "sketches")
        self.frames = frames
        """uint8 (N, 72, 96, 3)."""
        self.values = np.asarray(values, np.float32)
        """float32 (N,)."""
        self.sketch_ids = np.asarray([str(s) for s in sketch_ids])
        """str (N,)."""
        if not (len(self.frames) == len(self.values) == len(self.sketch_ids)):
            raise ValueError(
                f"sketches: {len(frames)} frames, {len(self.values)} values and "
                f"{len(self.sketch_ids)} sketch ids must be as many"
            )
        self.groups = group_of(self.values)
        """int64 (N,): 0 apple, 1 hazard, 2 neither."""

    @classmethod
    def from_files(cls, paths: Sequence[str | Path]) -> SketchSource:
        """Pool the timesteps of several sketch files."""
        frames, values, ids = [], [], []
        for p in map(Path, paths):
            with np.load(p, allow_pickle=False) as z:
                _check_frames(z["frames"], str(p))
                frames.append(z["frames"])
                values.append(z["values"].astype(np.float32))
                if "sketch_ids" in z.files:
                    ids.append(z["sketch_ids"].astype(str))
                else:
                    ids.append(np.full(len(z["values"]), p.stem))
        if not frames:
            raise FileNotFoundError("no sketch files given")
        return cls(np.concatenate(frames), np.concatenate(values), np.concatenate(ids))

    @classmethod
    def from_dir(cls, directory: str | Path, pattern: str = "*.npz") -> SketchSource:
        """All sketch files in a directory, sorted by name."""
        paths = sorted(Path(directory).glob(pattern))
        if not paths:
            raise FileNotFoundError(f"no {pattern} sketch files in {directory}")
        return cls.from_files(paths)

    def __len__(self) -> int:
        return len(self.values)

    def subset(self, indices: np.ndarray) -> SketchSource:
        """The timesteps at ``indices``."""
        return SketchSource(self.frames[indices], self.values[indices], self.sketch_ids[indices])

    def split(self, test_fraction: float, seed: int) -> tuple[SketchSource, SketchSource]:
        """(train, test) split within each group (appendix "Test set feedback")."""
        train, test = split_within_groups(self.groups, test_fraction, seed)
        return self.subset(train), self.subset(test)

    def fingerprint(self) -> str:
        """A short data version: hash of the contents."""
        h = hashlib.sha256(self.frames.tobytes())
        h.update(self.values.tobytes())
        h.update("\0".join(self.sketch_ids.tolist()).encode())
        return h.hexdigest()[:16]


class BalancedSampler:
    """Batches with fixed shares per group (default 0.4 / 0.3 / 0.3 apple / hazard / neither).

    Counts per batch are the proportions times the batch size rounded by largest remainder;
    the shares of empty groups go to the others in proportion. Within a group indices are drawn
    uniformly with replacement.
    """

    def __init__(
        self,
        groups: np.ndarray,
        batch_size: int,
        proportions: Sequence[float] = GROUP_PROPORTIONS,
    ) -> None:
        groups = np.asarray(groups)
        self.members = [np.flatnonzero(groups == g) for g in range(len(proportions))]
        p = np.array([w if len(m) else 0.0 for w, m in zip(proportions, self.members, strict=True)])
        if p.sum() <= 0:
            raise ValueError("no data in any group to sample from")
        p = p / p.sum()
        raw = p * batch_size
        counts = np.floor(raw).astype(int)
        for i in np.argsort(-(raw - counts))[: batch_size - counts.sum()]:
            counts[i] += 1
        self.counts = counts
        """Indices drawn from each group per batch."""
        self.batch_size = batch_size

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """Indices of one batch (batch_size,), grouped (shuffle if order matters)."""
        parts = [
            m[rng.integers(0, len(m), size=c)]
            for m, c in zip(self.members, self.counts, strict=True)
            if c
        ]
        return np.concatenate(parts)


# -- sparse labels ------------------------------------------------------------------------------


def save_labels(path: str | Path, frames: np.ndarray, labels: np.ndarray) -> Path:
    """Write one label file (a clip of consecutive frames with a label per frame)."""
    frames = np.asarray(frames)
    labels = np.asarray(labels, np.int8)
    _check_frames(frames, str(path))
    if labels.shape != (len(frames),):
        raise ValueError(f"{path}: labels must be ({len(frames)},), got {labels.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, frames=frames, labels=labels)
    return path


class LabelSource:
    """Labelled frames of clips for the sparse classifier; item i = (clip, frame) whose stack is
    the ``stack`` frames ending at that frame (the clip's first frame repeated before its start).
    """

    def __init__(self, clips: Sequence[tuple[np.ndarray, np.ndarray]], stack: int = 5) -> None:
        self.clips = []
        for i, (frames, labels) in enumerate(clips):
            _check_frames(frames, f"label clip {i}")
            labels = np.asarray(labels, np.int64)
            if labels.shape != (len(frames),):
                raise ValueError(
                    f"label clip {i}: labels must be ({len(frames)},), got {labels.shape}"
                )
            self.clips.append((frames, labels))
        self.stack = stack
        items = [(c, t) for c, (_, lab) in enumerate(self.clips) for t in np.flatnonzero(lab >= 0)]
        self.items = np.asarray(items, np.int64).reshape(-1, 2)
        """(N, 2): clip index, frame index of each labelled frame."""
        self.labels = np.asarray([self.clips[c][1][t] for c, t in self.items], np.int64).reshape(-1)
        """(N,) label of each item."""

    @classmethod
    def from_files(cls, paths: Sequence[str | Path], stack: int = 5) -> LabelSource:
        """Clips from label files."""
        clips = []
        for p in paths:
            with np.load(p, allow_pickle=False) as z:
                clips.append((z["frames"], z["labels"]))
        return cls(clips, stack)

    @classmethod
    def from_dir(cls, directory: str | Path, stack: int = 5) -> LabelSource:
        """All label files in a directory, sorted by name."""
        paths = sorted(Path(directory).glob("*.npz"))
        if not paths:
            raise FileNotFoundError(f"no *.npz label files in {directory}")
        return cls.from_files(paths, stack)

    def __len__(self) -> int:
        return len(self.items)

    def subset(self, indices: np.ndarray) -> LabelSource:
        """A view with only the items at ``indices`` labelled."""
        keep = self.items[indices]
        clips = []
        for c, (frames, _) in enumerate(self.clips):
            lab = np.full(len(frames), -1, np.int64)
            sel = keep[keep[:, 0] == c]
            lab[sel[:, 1]] = self.clips[c][1][sel[:, 1]]
            clips.append((frames, lab))
        return LabelSource(clips, self.stack)

    def split(self, test_fraction: float, seed: int) -> tuple[LabelSource, LabelSource]:
        """(train, test) split within each label."""
        train, test = split_within_groups(self.labels, test_fraction, seed)
        return self.subset(train), self.subset(test)

    def stacks(self, indices: np.ndarray) -> np.ndarray:
        """uint8 (B, stack, 72, 96, 3) frame stacks of the items at ``indices``."""
        out = np.empty((len(indices), self.stack, *FRAME_HWC), np.uint8)
        for b, (c, t) in enumerate(self.items[indices]):
            frames = self.clips[c][0]
            idx = np.clip(np.arange(t - self.stack + 1, t + 1), 0, None)
            out[b] = frames[idx]
        return out

    def fingerprint(self) -> str:
        """A short data version: hash of the contents."""
        h = hashlib.sha256()
        for frames, labels in self.clips:
            h.update(frames.tobytes())
            h.update(labels.tobytes())
        return h.hexdigest()[:16]
