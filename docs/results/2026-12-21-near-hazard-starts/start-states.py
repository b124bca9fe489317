"""Offline: where near-hazard start states put a clip, in the real arena.

    .venv/bin/python start-states.py <dataset folder with train/ and test/ npz files>

(e.g. a `synthesize_queries` job's ``inputs/dataset``.) For each design (the held-out or all
demonstrations; 0.5 or 0.25 m; uniform start states for comparison) it draws 32 start
states as ``models.synthesis.plan_batches`` does, replays each demonstration's prefix and
then the round's random actions (the correlated random process of the first round) in the
arena, and counts the clips the simulated sketcher draws -1 on, the -1 frames, and the share
of those whose real frame shows a block (over 2% of its pixels in the blocks' red).
"""

import sys
from pathlib import Path

import numpy as np

import sim
from models.data import TrajectorySource
from models.demonstration_clips import near_hazard_frames
from models.synthesis import SynthesisConfig, plan_batches, random_action_sequences

root = Path(sys.argv[1])
sources = {
    "held out": TrajectorySource(sorted((root / "test").glob("*.npz"))),
    "all": TrajectorySource(sorted(root.glob("*/*.npz"))),
}


def red_share(frames: np.ndarray) -> np.ndarray:
    f = np.asarray(frames).astype(int)
    return ((f[..., 0] > 110) & (f[..., 1] < 70) & (f[..., 2] < 70)).mean(axis=(-1, -2))


for name, source in sources.items():
    for distance in (0.5, 0.25):
        moments = near_hazard_frames(source, distance)
        print(
            f"{name} ({len(source)} demonstrations): {len(moments)} frames within {distance} m, "
            f"in {len({i for i, _ in moments})} demonstrations"
        )
designs = [
    ("held out", 0.5, 1.0),
    ("all", 0.5, 1.0),
    ("all", 0.25, 1.0),
    ("held out", 0.5, 0.0),
]
for name, distance, share in designs:
    source = sources[name]
    config = SynthesisConfig(
        num_queries=32,
        batch_size=32,
        clip_frames=50,
        start_near_hazard_share=share,
        near_hazard_distance=distance,
    )
    clips = minus_one = in_view = 0
    for batch in plan_batches(config, source):
        actions = random_action_sequences(len(batch.trajectories), 50, seed=0, batch_index=0)
        for trajectory, prefix, clip in zip(
            batch.trajectories, batch.prefixes(), actions.numpy(), strict=True
        ):
            demo = source[source.ids.index(trajectory)]
            replayed = np.concatenate([demo.actions[: prefix - 1], clip])[:900]
            rep = sim.replay(demo.variant, demo.seed, replayed)
            values = sim.oracle_sketch_clip(rep.infos[prefix:])
            shown = red_share(rep.frames[prefix:]) > 0.02
            clips += bool((values == -1).any())
            minus_one += int((values == -1).sum())
            in_view += int(((values == -1) & shown).sum())
    label = f"{name}, {distance} m" if share else f"{name}, uniform start states"
    print(
        f"{label}: {clips} of 32 clips with -1, {minus_one} -1 frames, "
        f"{in_view / max(minus_one, 1):.0%} of them with a block in view"
    )
