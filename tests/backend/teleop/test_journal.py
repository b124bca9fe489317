"""backend.teleop.journal: what the web process keeps of an episode, and its rebuild."""

from __future__ import annotations

import json

import numpy as np
import pytest
from support.api import Api
from support.journals import VARIANT, frame_message, played

from backend.tables import Demonstration
from backend.teleop.journal import EpisodeJournal, JournalEpisode, rebuild, salvage
from backend.teleop.protocol import FLAG_EPISODE_END, FLAG_EPISODE_START

_frame = frame_message
_played = played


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
    assert list(episode.keys) == [0b0001, 0b0001, 0b0011] and list(episode.seqs) == [1, 1, 3]
    assert (episode.apples, episode.violations) == (1, 4)
    # The arena's episode_end for another episode leaves it; for this one, clears it.
    journal.text(json.dumps({"type": "episode_end", "episode": 1}))
    assert journal.in_progress() is episode
    journal.text(json.dumps({"type": "episode_end", "episode": 2}))
    assert journal.in_progress() is None


def test_a_finished_episode_is_kept_until_the_arena_says_it_stored_it() -> None:
    journal = EpisodeJournal(variant=VARIANT, user_id=3)
    journal.started(1, 7, 8)
    journal.frame(_frame(1, 0))
    journal.frame(_frame(2, 0, flags=FLAG_EPISODE_END))
    assert journal.in_progress() is None  # no longer in progress...
    (ended,) = journal.pending()  # ...but not stored yet: the arena does that off its loop
    assert (ended.number, ended.steps, ended.ended) == (1, 2, True)
    journal.started(2, 9, 10)  # the next one starts before the first is stored
    journal.frame(_frame(1, 0, episode=2))
    assert [e.number for e in journal.pending()] == [1, 2]
    journal.text(json.dumps({"type": "episode_end", "episode": 1, "stored": True}))
    assert [e.number for e in journal.pending()] == [2]
    # A client that leaves discarding the episode in progress: the arena drops it.
    journal.discard()
    assert journal.pending() == [] and journal.in_progress() is None
    # An episode that ended at its reset frame has nothing worth keeping.
    journal.started(3, 1, 2)
    journal.frame(_frame(0, 0, episode=3, flags=FLAG_EPISODE_START))
    journal.frame(_frame(0, 0, episode=3, flags=FLAG_EPISODE_END))
    assert journal.pending() == []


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
    sessions = api.app.state.sessionmaker
    episode = journal.in_progress()
    assert episode is not None
    message = salvage(sessions, api.store, variant=VARIANT, user_id=cora, episode=episode)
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

    bad = JournalEpisode(2, 12, 5, [0b0001] * 3, [1, 2, 3], apples=2)
    refused = salvage(sessions, api.store, variant=VARIANT, user_id=cora, episode=bad)
    assert refused["stored"] is False and "the contractor saw" in refused["error"]
    with api.db() as session:
        assert session.query(Demonstration).count() == 1  # nothing half-written

    # The same episode again (its arena stored it before its server stopped): not twice.
    again = salvage(sessions, api.store, variant=VARIANT, user_id=cora, episode=episode)
    assert again["stored"] is True and again["demonstration_id"] == message["demonstration_id"]
    with api.db() as session:
        assert session.query(Demonstration).count() == 1


def test_an_episode_that_ended_before_its_arena_died_is_stored_whole(api: Api) -> None:
    cora = api.user("cora", "contractor").id
    journal, _ = _played([0b0001] * 12)
    journal.frame(_frame(13, 112, flags=FLAG_EPISODE_END))  # its last frame
    journal.input(113, 0b0001)
    (episode,) = journal.pending()
    assert episode.ended and episode.steps == 13
    message = salvage(
        api.app.state.sessionmaker, api.store, variant=VARIANT, user_id=cora, episode=episode
    )
    assert message["stored"] is True and message["incomplete"] is False
    with api.db() as session:
        demo = session.get(Demonstration, message["demonstration_id"])
        assert (demo.length, demo.incomplete) == (13, False)
