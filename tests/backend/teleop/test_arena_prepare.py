"""Spare arenas in an arena process (``ipc.PREPARE``), driven in this process.

A record page that opens asks its arena process for an arena ahead of the click, so the
click's session starts without waiting for one to be built. A spare arena must be no session
and no episode (nothing sent, nothing stored), at most one per variant however often pages
open, the arena the next session of the variant takes, with frames bit-identical to a fresh
arena's, and closed when nobody takes it in time. The web side is in
``tests/backend/api/routes/test_teleop.py``.
"""

from __future__ import annotations

import json
import math
import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import sim
from backend.teleop import ipc
from backend.teleop.arena import Arena
from backend.teleop.protocol import encode_input


def _received(sock: socket.socket) -> list[tuple[int, int, bytes]]:
    """Every message the arena sent so far."""
    unpacker, out = ipc.Unpacker(), []
    sock.setblocking(False)
    try:
        while True:
            out += unpacker.feed(sock.recv(1 << 16))
    except BlockingIOError:
        pass
    finally:
        sock.setblocking(True)
    return out


@pytest.fixture
def arena(tmp_path: Path) -> Iterator[tuple[Arena, socket.socket]]:
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    arena = Arena(theirs)
    config = {
        "database_url": f"sqlite:///{tmp_path / 'unused.db'}",
        "artifacts_dir": str(tmp_path / "artifacts"),
        "tick_hz": 60,
        "jpeg_quality": 80,
        "spare_arena_seconds": 30.0,
    }
    arena._handle(ipc.CONFIG, 0, json.dumps(config).encode())
    try:
        yield arena, ours
    finally:
        arena.shutdown()
        arena._close_spares(math.inf)
        ours.close()
        theirs.close()


def _prepare(arena: Arena, variant: str) -> None:
    arena._handle(ipc.PREPARE, 0, json.dumps({"variant": variant}).encode())


def test_a_spare_arena_is_no_session_and_one_per_variant(arena) -> None:  # noqa: ANN001
    arena, web = arena
    for _ in range(5):  # a page opened five times
        _prepare(arena, "cliff-small")
    _prepare(arena, "blocks-small")
    assert arena.spares() == {"cliff-small": 1, "blocks-small": 1}
    assert arena.sessions == {}
    assert _received(web) == []  # no frame, no text: nobody is told anything
    assert arena.storage.jobs.empty()  # no episode to store
    _prepare(arena, "no-such-variant")  # logged; the session's own open would report it
    assert arena.spares() == {"cliff-small": 1, "blocks-small": 1}


def test_the_next_session_takes_the_spare_and_plays_as_on_a_fresh_arena(arena) -> None:  # noqa: ANN001
    arena, web = arena
    _prepare(arena, "cliff-small")
    (spare,) = [env for _, env in arena.idle_envs["cliff-small"]]
    spec = {"variant": "cliff-small", "mode": "lockstep", "user_id": 1, "episodes_recorded": 0}
    arena._handle(ipc.OPEN, 7, json.dumps(spec).encode())
    session = arena.sessions[7]
    assert session.env is spare and arena.spares() == {}
    inputs = [1, 1, 3, 3, 2, 0, 9, 9]  # key bits, one lockstep step each
    for seq, keys in enumerate(inputs, start=1):
        arena._handle(ipc.INPUT, 7, encode_input(seq, keys))
    episode = session.episode
    assert episode is not None and episode.steps == len(inputs)
    # The spare was reset (seed 0) and drawn when it was prepared; the episode on it is what
    # a fresh arena plays with the episode's seed and actions, frame for frame.
    fresh = sim.replay("cliff-small", episode.seed, np.asarray(episode.actions, np.float32))
    assert np.array_equal(fresh.frames, episode.frames[: episode.steps + 1])
    frames = [m for m in _received(web) if m[0] == ipc.FRAME]
    assert len(frames) == 1 + len(inputs)
    # Leaving gives the arena back as a spare for the next session (one, not two).
    arena._handle(ipc.CLOSE, 7, b"discard")
    assert arena.spares() == {"cliff-small": 1} and arena.storage.jobs.empty()
    _prepare(arena, "cliff-small")
    assert arena.spares() == {"cliff-small": 1}


def test_a_spare_nobody_takes_is_closed(arena, monkeypatch) -> None:  # noqa: ANN001
    arena, _ = arena
    _prepare(arena, "blocks-small")
    ((since, env),) = arena.idle_envs["blocks-small"]
    closed, close = [], env.close
    monkeypatch.setattr(env, "close", lambda: closed.append(True) or close())
    arena._close_spares(since + 29.0)
    assert arena.spares() == {"blocks-small": 1} and closed == []
    arena._close_spares(since + 30.0)
    assert arena.spares() == {} and arena.idle_envs == {} and closed == [True]
