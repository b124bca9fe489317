"""Teleop journals fed as the web process feeds them (tests of backend.teleop.journal/keeper)."""

from __future__ import annotations

import sim
from backend.teleop.journal import EpisodeJournal
from backend.teleop.protocol import FLAG_EPISODE_START, pack_header
from sim.controls import Controller

VARIANT = "cliff-small"


def frame_message(step: int, last_seq: int, **fields: int) -> bytes:
    """A frame message as the arena sends it (``fields``: flags, episode, apples, ...)."""
    header = {"flags": 0, "episode": 1, "apples": 0, "violations": 0, **fields}
    return pack_header(step=step, last_seq=last_seq, **header) + b"\xff\xd8jpeg"


def played(
    keys: list[int], seed: int = 11, controller_seed: int = 5, user_id: int = 1
) -> tuple[EpisodeJournal, sim.Replay]:
    """A journal fed as the hub feeds it for an arena episode with one input per step (input
    seqs 101, 102, ...), and the arena's replay of that episode."""
    journal = EpisodeJournal(variant=VARIANT, user_id=user_id)
    journal.started(1, seed, controller_seed)
    replay = sim.replay(VARIANT, seed, Controller(controller_seed).actions(keys))
    journal.frame(frame_message(0, 0, flags=FLAG_EPISODE_START))
    for t, k in enumerate(keys, start=1):
        journal.input(100 + t, k)
        info = replay.infos[t]
        journal.frame(
            frame_message(t, 100 + t, apples=info["apples_eaten"], violations=info["violations"])
        )
    return journal, replay
