"""backend.teleop.journal: what the web process keeps of an episode, and its rebuild."""

from __future__ import annotations

import json

import numpy as np
import pytest
from support.api import Api

import sim
from backend.tables import Demonstration
from backend.teleop.journal import EpisodeJournal, JournalEpisode, rebuild, salvage
from backend.teleop.protocol import FLAG_EPISODE_END, FLAG_EPISODE_START, pack_header
from sim.controls import Controller

VARIANT = "cliff-small"


def _frame(step: int, last_seq: int, **fields: int) -> bytes:
    """A frame message as the arena sends it (``fields``: flags, episode, apples, ...)."""
    header = {"flags": 0, "episode": 1, "apples": 0, "violations": 0, **fields}
    return pack_header(step=step, last_seq=last_seq, **header) + b"\xff\xd8jpeg"


def _played(
    keys: list[int], seed: int = 11, controller_seed: int = 5
) -> tuple[EpisodeJournal, sim.Replay]:
    """A journal fed as the hub feeds it for an arena episode with one input per step."""
    journal = EpisodeJournal(variant=VARIANT, user_id=1)
    journal.started(1, seed, controller_seed)
    replay = sim.replay(VARIANT, seed, Controller(controller_seed).actions(keys))
    journal.frame(_frame(0, 0, flags=FLAG_EPISODE_START))
    for t, k in enumerate(keys, start=1):
        journal.input(100 + t, k)
        info = replay.infos[t]
        journal.frame(
            _frame(t, 100 + t, apples=info["apples_eaten"], violations=info["violations"])
        )
    return journal, replay


def test_the_journal_records_the_input_each_frame_applied() -> None:
    journal = EpisodeJournal(variant=VARIANT, user_id=3)
    assert journal.in_progress() is None
    journal.input(1, 0b0001)
    journal.started(2, 7, 8)
    journal.frame(_frame(0, 0, episode=2, flags=FLAG_EPISODE_START))
    assert journal.in_progress() is None  # no step yet: nothing worth keeping
    journal.frame(_frame(1, 1, episode=2))
    journal.input(2, 0b0010)
    journal.input(3, 0b0011)
    journal.frame(_frame(2, 1, episode=2))  # input 2 came after this tick
    journal.frame(_frame(2, 1, episode=2))  # a repeat changes nothing
    journal.frame(_frame(3, 3, episode=2, apples=1, violations=4))  # 2 was overtaken by 3
    journal.frame(_frame(4, 3, episode=1))  # another episode's frame: ignored
    episode = journal.in_progress()
    assert episode is not None
    assert (episode.number, episode.seed, episode.controller_seed) == (2, 7, 8)
    assert episode.keys == [0b0001, 0b0001, 0b0011] and episode.seqs == [1, 1, 3]
    assert (episode.apples, episode.violations) == (1, 4)
    # The arena's episode_end for another episode leaves it; for this one, clears it.
    journal.text(json.dumps({"type": "episode_end", "episode": 1}))
    assert journal.in_progress() is episode
    journal.text(json.dumps({"type": "episode_end", "episode": 2}))
    assert journal.in_progress() is None


def test_a_finished_episode_is_left_to_the_arena() -> None:
    journal = EpisodeJournal(variant=VARIANT, user_id=3)
    journal.started(1, 7, 8)
    journal.frame(_frame(1, 0))
    journal.frame(_frame(2, 0, flags=FLAG_EPISODE_END))
    assert journal.in_progress() is None


def test_the_rebuild_is_the_arenas_episode_bit_for_bit() -> None:
    keys = [0b0001] * 20 + [0b0011] * 15 + [0b1001] * 10
    journal, replay = _played(keys)
    episode = journal.in_progress()
    assert episode is not None and episode.steps == len(keys)
    frames, actions, infos = rebuild(VARIANT, episode)
    np.testing.assert_array_equal(frames, replay.frames)
    np.testing.assert_array_equal(actions, replay.actions)
    assert infos[0]["controller_seed"] == 5 and infos[0]["teleop_keys"] is None
    assert [i["teleop_keys"] for i in infos[1:]] == keys
    assert [i["teleop_seq"] for i in infos[1:]] == list(range(101, 101 + len(keys)))
    # A replay that does not end where the contractor was is refused, not stored.
    wrong = JournalEpisode(1, 11, 5, list(keys), list(episode.seqs), apples=3, violations=0)
    with pytest.raises(ValueError, match="the contractor saw"):
        rebuild(VARIANT, wrong)


def test_salvage_stores_it_incomplete_and_says_so(api: Api) -> None:
    cora = api.user("cora", "contractor").id
    journal, replay = _played([0b0001] * 30)
    journal.user_id = cora
    message = salvage(api.app.state.sessionmaker, api.store, journal, journal.in_progress())
    assert message["stored"] is True and message["incomplete"] is True
    assert (message["reason"], message["steps"], message["episodes_recorded"]) == (
        "arena_failed",
        30,
        0,  # an incomplete episode is not counted as recorded
    )
    with api.db() as session:
        demo = session.get(Demonstration, message["demonstration_id"])
        assert (demo.contractor_id, demo.variant, demo.seed, demo.length) == (cora, VARIANT, 11, 30)
        assert demo.incomplete
        frames = api.store.load_frames(demo.frames_artifact)
    np.testing.assert_array_equal(frames, replay.frames)

    bad = JournalEpisode(2, 11, 5, [0b0001] * 3, [1, 2, 3], apples=2)
    refused = salvage(api.app.state.sessionmaker, api.store, journal, bad)
    assert refused["stored"] is False and "the contractor saw" in refused["error"]
    with api.db() as session:
        assert session.query(Demonstration).count() == 1  # nothing half-written
