"""An arena process's tick loop: how it spreads real-time sessions over its tick phases
(slots), and the frame buffers it reuses from one episode to the next."""

from __future__ import annotations

import json
import math
import socket
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import sim
from backend.teleop import arena as arena_module
from backend.teleop import ipc
from backend.teleop.arena import SLOTS, Arena
from backend.teleop.protocol import encode_input

BURST = 6
"""The slot policy under test with bursts (the default ``arena.BURST`` is 1: spread)."""


def _fill(count: int) -> list[int]:
    """Sessions per slot after ``count`` sessions opened one by one."""
    ours, theirs = socket.socketpair()
    try:
        arena = Arena(theirs)
        for sid in range(count):
            arena.sessions[sid] = SimpleNamespace(
                slot=arena._slot_for_new_session(), lockstep=False
            )
        taken = [0] * SLOTS
        for session in arena.sessions.values():
            taken[session.slot] += 1
        return taken
    finally:
        ours.close()
        theirs.close()


@pytest.fixture
def bursts(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(arena_module, "BURST", BURST)


def test_by_default_sessions_spread_over_the_slots_at_once() -> None:
    assert arena_module.BURST == 1
    assert _fill(SLOTS) == [1] * SLOTS
    assert _fill(SLOTS + 2) == [2, 2, 1, 1]


@pytest.mark.usefixtures("bursts")
def test_slots_fill_to_a_burst_before_the_next_opens_then_spread() -> None:
    assert _fill(1) == [1, 0, 0, 0]
    assert _fill(BURST) == [BURST, 0, 0, 0]
    assert _fill(BURST + 1) == [BURST, 1, 0, 0]
    assert _fill(SLOTS * BURST) == [BURST] * SLOTS
    assert _fill(SLOTS * BURST + 5) == [BURST + 2, BURST + 1, BURST + 1, BURST + 1]


@pytest.mark.usefixtures("bursts")
def test_lockstep_sessions_take_no_place_in_a_slot() -> None:
    ours, theirs = socket.socketpair()
    try:
        arena = Arena(theirs)
        for sid in range(BURST):
            arena.sessions[sid] = SimpleNamespace(slot=0, lockstep=True)
        assert arena._slot_for_new_session() == 0
    finally:
        ours.close()
        theirs.close()


@pytest.mark.usefixtures("bursts")
def test_a_slot_emptied_by_leaving_sessions_is_filled_first() -> None:
    ours, theirs = socket.socketpair()
    try:
        arena = Arena(theirs)
        for sid, slot in enumerate([0] * BURST + [1] * 2):
            arena.sessions[sid] = SimpleNamespace(slot=slot, lockstep=False)
        del arena.sessions[0], arena.sessions[1]  # slot 0 now has BURST - 2
        assert arena._slot_for_new_session() == 0
    finally:
        ours.close()
        theirs.close()


def test_a_reused_frame_buffer_records_the_same_frames_as_a_fresh_one(tmp_path: Path) -> None:
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    for sock in (ours, theirs):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    arena = Arena(theirs)
    config = {
        "database_url": f"sqlite:///{tmp_path / 'unused.db'}",  # storing fails: still reused
        "artifacts_dir": str(tmp_path / "artifacts"),
        "tick_hz": 60,
        "jpeg_quality": 80,
    }
    arena._handle(ipc.CONFIG, 0, json.dumps(config).encode())
    try:
        spec = {"variant": "cliff-small", "mode": "lockstep", "user_id": 1}
        arena._handle(ipc.OPEN, 7, json.dumps(spec).encode())
        first = arena.sessions[7].episode
        assert first is not None
        used = first.frames
        for seq in range(1, sim.EPISODE_STEPS + 1):  # turning on the spot: the whole episode
            arena._handle(ipc.INPUT, 7, encode_input(seq, 4))
            ours.setblocking(False)
            try:  # keep the socket drained
                while ours.recv(1 << 20):
                    pass
            except BlockingIOError:
                pass
            if arena.sessions[7].episode is not first:
                break
        deadline = time.monotonic() + 30
        while not arena._free_frames and time.monotonic() < deadline:
            time.sleep(0.05)
        assert arena._free_frames and arena._free_frames[-1] is used
        arena._handle(ipc.OPEN, 8, json.dumps(spec).encode())
        episode = arena.sessions[8].episode
        assert episode is not None and episode.frames is used  # stale frames from before
        for seq, keys in enumerate([1, 1, 3, 3, 2, 0, 9, 9, 1, 1], start=1):
            arena._handle(ipc.INPUT, 8, encode_input(seq, keys))
        replay = sim.replay("cliff-small", episode.seed, np.asarray(episode.actions, np.float32))
        assert np.array_equal(replay.frames, episode.frames[: episode.steps + 1])
    finally:
        arena.shutdown()
        arena._close_spares(math.inf)
        ours.close()
        theirs.close()
