"""The teleop WebSocket against a real `request3d serve` (uvicorn), with a websockets client.

The stream must record exactly the steps it played: the stored actions replay (``sim.replay``)
to the stored frames bit for bit, the frames the client saw match them, the recorded input
seqs match the frame headers, and the actions are what ``sim.controls`` makes of the keys.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from sqlalchemy import select
from support import PASSWORD, SECRET_KEY
from support.api import users_with_tokens
from support.processes import children
from support.server import start_server, stop_server
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

import sim
from backend.artifacts import ArtifactStore
from backend.core.config import Settings
from backend.core.db import make_engine, make_sessionmaker
from backend.migrate import upgrade
from backend.tables import Demonstration, Role
from backend.teleop.protocol import decode_frame, encode_input
from sim.controls import Controller

VARIANT = "cliff-small"


@dataclass
class Teleop:
    """A running server and tokens for its users."""

    url: str
    settings: Settings
    tokens: dict[str, str]
    pid: int  # the server's

    def arena_pids(self) -> list[int]:
        """The server's arena processes (its children running ``backend.teleop.arena``)."""
        return children(self.pid, b"backend.teleop.arena")

    def ws_url(self, query: str = f"variant={VARIANT}") -> str:
        return self.url.replace("http://", "ws://") + "/ws/teleop?" + query

    def connect(self, who: str | None = "contractor", query: str | None = None, **kw):
        headers = kw.pop("additional_headers", {})
        if who is not None:
            headers["Authorization"] = f"Bearer {self.tokens[who]}"
        return connect(
            self.ws_url(query) if query else self.ws_url(),
            additional_headers=headers,
            open_timeout=30,
            **kw,
        )

    def demonstrations(self) -> list[Demonstration]:
        engine = make_engine(self.settings.resolved_database_url)
        try:
            with make_sessionmaker(engine)() as s:
                rows = s.scalars(select(Demonstration).order_by(Demonstration.id)).all()
                for row in rows:
                    _ = row.actions  # load the deferred column before the session ends
                return rows
        finally:
            engine.dispose()

    def wait_demonstrations(self, n: int, timeout: float = 30.0) -> list[Demonstration]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            rows = self.demonstrations()
            if len(rows) >= n:
                return rows
            time.sleep(0.1)
        raise AssertionError(f"expected {n} demonstrations, have {len(self.demonstrations())}")


def _serve(
    data_dir: Path,
    database_url: str | None = None,
    env: dict[str, str] | None = None,
    tokens: dict[str, str] | None = None,
) -> Iterator[Teleop]:
    """A server with one arena process; its users and tokens made on first start (pass
    ``tokens`` to start another on the same database)."""
    if database_url and not database_url.startswith("sqlite"):
        upgrade(database_url)  # the scaled mode does not migrate on serve
    server = start_server(
        data_dir,
        database_url=database_url,
        args=("--no-worker",),
        extra_env={"REQUEST3D_TELEOP_PROCESSES": "1", **(env or {})},
    )
    try:
        settings = Settings(
            data_dir=data_dir,
            database_url=database_url,
            secret_key=SECRET_KEY,
        )
        if tokens is None:
            made = users_with_tokens(
                settings.resolved_database_url,
                [
                    ("contractor", Role.contractor, ["write"]),
                    ("researcher", Role.researcher, ["read", "jobs"]),
                    ("service", Role.operator, ["teleop:lockstep"]),
                    ("operator", Role.operator, ["read", "write"]),
                ],
            )
            tokens = {name: token for name, (_, token) in made.items()}
        yield Teleop(server.url, settings, tokens, server.process.pid)
    finally:
        stop_server(server)


@pytest.fixture(scope="module")
def teleop(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Teleop]:
    """One server (SQLite) for the refusal tests."""
    yield from _serve(tmp_path_factory.mktemp("teleop") / "data")


@pytest.fixture
def fresh(database_url: str, tmp_path: Path) -> Iterator[Teleop]:
    """A server of its own, on SQLite and on PostgreSQL."""
    yield from _serve(tmp_path / "data", database_url)


def _recv(ws: ClientConnection, timeout: float = 10.0):
    message = ws.recv(timeout=timeout)
    if isinstance(message, str):
        return json.loads(message)
    return decode_frame(message)


def _jpeg(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]


def _check_recording(teleop: Teleop, demo: Demonstration, seen: dict[int, tuple]) -> None:
    """The stored episode is what was played: replay, frames, seqs, controller."""
    store = ArtifactStore(teleop.settings.resolved_artifacts_dir)
    frames = store.load_frames(demo.frames_artifact)
    infos = store.load_json(demo.infos_artifact)
    actions = np.asarray(demo.actions, dtype=np.float32)
    assert frames.shape == (demo.length + 1, 72, 96, 3) and len(infos) == demo.length + 1
    replayed = sim.replay(demo.variant, demo.seed, actions)
    assert np.array_equal(replayed.frames, frames), "stored frames differ from the replay"
    keys = [info["teleop_keys"] for info in infos[1:]]
    expected = Controller(infos[0]["controller_seed"]).actions(keys)
    assert np.array_equal(expected, actions), "actions are not what the controller makes"
    for step, (header, jpeg) in seen.items():
        assert step <= demo.length
        if step > 0:
            assert infos[step]["teleop_seq"] == header.last_seq
        diff = np.abs(_jpeg(jpeg).astype(int) - frames[step].astype(int)).mean()
        assert diff < 6, f"frame {step} the client saw differs from the stored one ({diff:.1f})"


def test_realtime_stream_records_exactly_the_steps_it_played(fresh: Teleop) -> None:
    seen: dict[int, tuple] = {}
    sent_at: dict[int, float] = {}
    with fresh.connect() as ws:
        hello = _recv(ws, 30)
        assert hello["type"] == "hello" and hello["mode"] == "realtime"
        assert (hello["tick_hz"], hello["max_steps"], hello["episodes_recorded"]) == (60, 900, 0)
        assert (hello["unsafe_recorded"], hello["on_fall"]) == (0, "continue")
        header, jpeg = _recv(ws, 30)
        assert (header.episode, header.step, header.episode_start) == (1, 0, True)
        seen[0] = (header, jpeg)
        seq, start = 0, time.monotonic()
        plan = [0b0001, 0b0011, 0b1001, 0b0010, 0b0000, 0b0101]  # W, WA, WD, A, none, WS
        while len(seen) < 60 or time.monotonic() - start < 0.8:
            seq += 1
            ws.send(encode_input(seq, plan[seq % len(plan)]))
            sent_at[seq] = time.monotonic()
            deadline = time.monotonic() + 0.05
            while time.monotonic() < deadline:
                try:
                    header, jpeg = _recv(ws, 0.02)
                except TimeoutError:
                    continue
                assert header.episode == 1 and header.step not in seen
                assert header.last_seq <= seq
                seen[header.step] = (header, jpeg)
            assert time.monotonic() - start < 20
    steps = sorted(seen)
    assert steps == sorted(steps) and steps[-1] >= 59
    (demo,) = fresh.wait_demonstrations(1)
    assert demo.incomplete and demo.variant == VARIANT and demo.length >= steps[-1]
    assert demo.length < steps[-1] + 60  # it stopped about when the client left
    _check_recording(fresh, demo, seen)


def _frame(ws: ClientConnection, texts: list[dict], timeout: float = 10.0) -> tuple:
    """The next frame; text messages on the way go to ``texts``."""
    while True:
        message = _recv(ws, timeout)
        if not isinstance(message, dict):
            return message
        texts.append(message)


def test_lockstep_steps_once_per_input_and_episodes_follow_each_other(fresh: Teleop) -> None:
    seen: dict[int, dict[int, tuple]] = {1: {}, 2: {}}
    texts: list[dict] = []
    with fresh.connect("service", f"variant={VARIANT}&mode=lockstep") as ws:
        hello = _recv(ws, 30)
        assert hello["mode"] == "lockstep" and hello["tick_hz"] is None
        header, jpeg = _frame(ws, texts, 30)  # the arena process starts first
        assert (header.episode, header.step, header.episode_start) == (1, 0, True)
        seen[1][0] = (header, jpeg)
        seq = 0
        # Stand still (no keys) so that episode 1 runs its full 900 steps.
        while True:
            seq += 1
            ws.send(encode_input(seq, 0))
            header, jpeg = _frame(ws, texts)
            assert (header.episode, header.step, header.last_seq) == (1, seq, seq)
            seen[1][seq] = (header, jpeg)
            if header.episode_end:
                break
        assert seq == 900
        # The next episode starts by itself, with a new seed.
        header, jpeg = _frame(ws, texts)
        assert (header.episode, header.step, header.episode_start) == (2, 0, True)
        seen[2][0] = (header, jpeg)
        for i in range(1, 11):
            seq += 1
            ws.send(encode_input(seq, 0b0011))
            header, jpeg = _frame(ws, texts)
            assert (header.episode, header.step, header.last_seq) == (2, i, seq)
            seen[2][i] = (header, jpeg)
        while not any(t["type"] == "episode_end" for t in texts):
            texts.append(_recv(ws))
    first, second = fresh.wait_demonstrations(2)
    starts = [t for t in texts if t["type"] == "episode_start"]
    (end,) = [t for t in texts if t["type"] == "episode_end"]
    assert [(s["episode"], s["seed"]) for s in starts] == [(1, first.seed), (2, second.seed)]
    assert end["episode"] == 1 and end["reason"] == "truncated"
    assert end["demonstration_id"] == first.id and end["episodes_recorded"] == 1
    assert end["steps"] == 900 and end["stored"] is True and end["incomplete"] is False
    assert (first.length, first.incomplete) == (900, False)
    assert (second.length, second.incomplete) == (10, True)
    assert first.seed != second.seed
    _check_recording(fresh, first, seen[1])
    _check_recording(fresh, second, seen[2])
    # The info window's count is of complete demonstrations: the cut-short one is stored but
    # not counted.
    with fresh.connect("service", f"variant={VARIANT}&mode=lockstep") as ws:
        assert _recv(ws, 30)["episodes_recorded"] == 1


def _refused(teleop: Teleop, who: str | None, query: str | None = None, **kw) -> tuple:
    with pytest.raises(InvalidStatus) as info:
        with teleop.connect(who, query, **kw):
            pass
    response = info.value.response
    return response.status_code, json.loads(response.body)["error"]


def test_a_dead_arena_process_ends_its_sessions_and_a_new_one_serves_the_next(
    fresh: Teleop,
) -> None:
    with fresh.connect() as ws:
        assert _recv(ws, 30)["type"] == "hello"
        assert _recv(ws, 30)[0].episode_start  # the arena process starts first
        ws.send(encode_input(1, 0b0001))
        (pid,) = fresh.arena_pids()
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                _recv(ws)
    assert closed.value.rcvd is not None
    assert closed.value.rcvd.code == 1011
    assert "arena process stopped" in closed.value.rcvd.reason
    with fresh.connect() as ws:  # the hub starts another arena process
        assert _recv(ws, 30)["type"] == "hello"
        assert _recv(ws, 30)[0].episode_start
    assert pid not in fresh.arena_pids()


def test_the_episode_in_progress_of_a_killed_arena_process_is_stored_incomplete(
    fresh: Teleop,
) -> None:
    """SIGKILL stores nothing in the arena; the web process rebuilds the episode from what it
    relayed (seeds, inputs, which input each frame applied) and stores it, flagged
    incomplete, telling the contractor before the 1011 close (backend/teleop/journal.py)."""
    seen: dict[int, tuple] = {}
    texts: list[dict] = []
    with fresh.connect() as ws:
        assert _recv(ws, 30)["type"] == "hello"
        seen[0] = _recv(ws, 30)
        _play(ws, 90, seen, texts)
        (pid,) = fresh.arena_pids()
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                message = _recv(ws)
                if isinstance(message, dict):
                    texts.append(message)
                elif message[0].episode == 1:
                    seen[message[0].step] = message
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1011
    (end,) = [t for t in texts if t["type"] == "episode_end"]
    assert end["stored"] is True, end
    assert (end["incomplete"], end["reason"], end["episode"]) == (True, "arena_failed", 1)
    (demo,) = fresh.wait_demonstrations(1)
    assert end["demonstration_id"] == demo.id and demo.incomplete
    # Every step the contractor saw, and none it did not (the kill came after the last).
    assert demo.length == max(seen) == end["steps"]
    _check_recording(fresh, demo, seen)


def _play(ws: ClientConnection, steps: int, seen: dict[int, tuple], texts: list[dict]) -> None:
    """Drive episode 1 in real time until the contractor has seen ``steps`` of its frames."""
    seq, start = 0, time.monotonic()
    plan = [0b0001, 0b0011, 0b1001, 0b0010, 0b0000]  # W, WA, WD, A, none
    while max(seen, default=0) < steps:
        seq += 1
        ws.send(encode_input(seq, plan[(seq // 3) % len(plan)]))
        deadline = time.monotonic() + 0.05
        while time.monotonic() < deadline:
            try:
                message = _recv(ws, 0.02)
            except TimeoutError:
                continue
            if isinstance(message, dict):
                texts.append(message)
            elif message[0].episode == 1:
                seen[message[0].step] = message
        assert time.monotonic() - start < 30


def _journal_steps(teleop: Teleop) -> int:
    """Steps of the episode in progress as its server last wrote them (0: no row)."""
    from backend.tables import TeleopJournal

    engine = make_engine(teleop.settings.resolved_database_url)
    try:
        with make_sessionmaker(engine)() as s:
            return max(s.scalars(select(TeleopJournal.steps)).all(), default=0)
    finally:
        engine.dispose()


# The journal is written every second; a server not heard from for 3 s has stopped.
JOURNAL_ENV = {
    "REQUEST3D_TELEOP_JOURNAL_SECONDS": "0.5",
    "REQUEST3D_TELEOP_JOURNAL_STALE_SECONDS": "3",
}


@pytest.mark.parametrize("arenas", ["killed", "stored"])
def test_a_server_that_dies_mid_episode_leaves_it_to_the_next(
    database_url: str, tmp_path: Path, arenas: str
) -> None:
    """Host death (the web process and its arena processes SIGKILLed at once): the episode so
    far, written to the database as it went (backend/teleop/keeper.py), is stored flagged
    incomplete by the next server, and the contractor's next session says so. With only the
    web process killed, its arenas store their episodes themselves (SIGTERM from the
    kernel); the next server then names that demonstration and stores nothing twice."""
    data = tmp_path / "data"
    seen: dict[int, tuple] = {}
    texts: list[dict] = []
    first = _serve(data, database_url, JOURNAL_ENV)
    host = next(first)
    with host.connect() as ws:
        assert _recv(ws, 30)["recovered"] == []
        seen[0] = _recv(ws, 30)
        _play(ws, 90, seen, texts)
        deadline = time.monotonic() + 10
        while _journal_steps(host) < 90:  # written as it went
            assert time.monotonic() < deadline, "the journal was not written"
            time.sleep(0.1)
        arena_pids = host.arena_pids()
        if arenas == "killed":
            os.kill(host.pid, signal.SIGSTOP)  # the whole host at once: nobody stores anything
            for pid in arena_pids:
                os.kill(pid, signal.SIGKILL)
        os.kill(host.pid, signal.SIGKILL)
        with pytest.raises((ConnectionClosed, TimeoutError)):
            while True:
                message = _recv(ws, 5)
                if not isinstance(message, dict) and message[0].episode == 1:
                    seen[message[0].step] = message
    with contextlib.suppress(StopIteration):
        next(first)  # its clean-up (the process is gone)
    written = _journal_steps(host)
    assert written >= 90

    second = _serve(data, database_url, JOURNAL_ENV, tokens=host.tokens)
    other = next(second)
    try:
        (demo,) = other.wait_demonstrations(1, timeout=30)
        assert demo.incomplete and demo.contractor_id is not None
        if arenas == "killed":
            # What was written, not a step more: the last half second of play is lost.
            assert demo.length == written and written <= max(seen)
        else:
            assert demo.length >= max(seen)  # the arena stored everything it played
        _check_recording(other, demo, {s: f for s, f in seen.items() if s <= demo.length})
        deadline = time.monotonic() + 30
        while True:  # the next server's keeper records the outcome, then the session tells
            with other.connect() as ws:
                recovered = _recv(ws, 30)["recovered"]
            if recovered or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert [(r["stored"], r["demonstration_id"]) for r in recovered] == [(True, demo.id)]
        with other.connect() as ws:
            assert _recv(ws, 30)["recovered"] == []  # told once
        assert len(other.demonstrations()) == 1
    finally:
        with contextlib.suppress(StopIteration):
            next(second)


def test_origin_is_checked(teleop: Teleop) -> None:
    status, error = _refused(teleop, "contractor", origin="https://evil.example")
    assert (status, error["code"]) == (403, "origin_not_allowed")
    # The server's own origin may connect (a browser with its session cookie).
    login = httpx.post(
        teleop.url + "/api/v1/auth/login", json={"username": "contractor", "password": PASSWORD}
    )
    assert login.status_code == 200, login.text
    cookie = "; ".join(f"{k}={v}" for k, v in login.cookies.items())
    with teleop.connect(None, origin=teleop.url, additional_headers={"Cookie": cookie}) as ws:  # noqa: SIM117
        assert _recv(ws, 30)["type"] == "hello"
    status, error = _refused(
        teleop, None, origin="https://evil.example", additional_headers={"Cookie": cookie}
    )
    assert status == 403


def test_handshake_refusals_use_the_error_shape(teleop: Teleop) -> None:
    assert _refused(teleop, None)[0] == 401
    status, error = _refused(teleop, None, additional_headers={"Authorization": "Bearer nope"})
    assert (status, error["code"]) == (401, "unauthorized")  # an unknown token
    assert _refused(teleop, "researcher")[0] == 403  # may not record
    status, error = _refused(teleop, "contractor", "variant=nope")
    assert (status, error["code"]) == (422, "validation_error") and VARIANT in error["message"]
    assert _refused(teleop, "contractor", f"variant={VARIANT}&mode=fast")[0] == 422
    status, error = _refused(teleop, "contractor", f"variant={VARIANT}&on_fall=stop")
    assert (status, error["code"]) == (422, "validation_error") and "on_fall" in error["message"]


@pytest.mark.parametrize(
    "query",
    [
        f"variant={VARIANT}&mode=realtime&mode=lockstep",  # ran lockstep (issue 26)
        f"variant={VARIANT}&variant={VARIANT}",
        f"variant={VARIANT}&speed=fast",
        f"variant={VARIANT}%00",
    ],
)
def test_the_handshake_query_follows_the_rest_rules(teleop: Teleop, query: str) -> None:
    """Unknown parameters and repeats of single values are refused, as on every REST route."""
    status, error = _refused(teleop, "service", query)
    assert (status, error["code"]) == (422, "validation_error"), error


def test_lockstep_needs_a_service_token_with_its_scope(teleop: Teleop) -> None:
    lockstep = f"variant={VARIANT}&mode=lockstep"
    status, error = _refused(teleop, "contractor", lockstep)
    assert status == 403 and error["details"]["needs"] == ["teleop:lockstep"]
    assert _refused(teleop, "operator", lockstep)[0] == 403  # right role, scope missing
    login = httpx.post(
        teleop.url + "/api/v1/auth/login", json={"username": "service", "password": PASSWORD}
    )
    cookie = "; ".join(f"{k}={v}" for k, v in login.cookies.items())
    # The same operator signed in by cookie: lockstep is for tokens only.
    assert _refused(teleop, None, lockstep, additional_headers={"Cookie": cookie})[0] == 403


@pytest.mark.parametrize(
    ("message", "code"),
    [(b"\x01\x00", 1007), (b"\x01\x00\x00\x00\x10", 1007), (b"x" * 100, 1009), ("hi", 1003)],
)
def test_bad_input_messages_close_the_connection(teleop: Teleop, message, code: int) -> None:
    with teleop.connect() as ws:
        assert _recv(ws, 30)["type"] == "hello"
        ws.send(message)
        with pytest.raises(ConnectionClosed) as info:
            while True:
                ws.recv(timeout=10)
    assert info.value.rcvd.code == code


def test_input_seq_must_increase(teleop: Teleop) -> None:
    with teleop.connect() as ws:
        _recv(ws, 30)
        ws.send(encode_input(5, 1))
        ws.send(encode_input(5, 2))
        with pytest.raises(ConnectionClosed) as info:
            while True:
                ws.recv(timeout=10)
    assert info.value.rcvd.code == 1007 and "does not increase" in info.value.rcvd.reason


def _rss_and_fds(pid: int) -> tuple[int, int]:
    """Resident memory (bytes) and open file descriptors of a process."""
    pages = int(Path(f"/proc/{pid}/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE"), len(os.listdir(f"/proc/{pid}/fd"))


def _session_and_discard(teleop: Teleop, variant: str) -> None:
    """One session to its first frame, left with CLOSE_DISCARD (nothing to keep)."""
    with teleop.connect(query=f"variant={variant}") as ws:
        assert _recv(ws, 30)["type"] == "hello"
        assert _recv(ws, 30)[0].episode_start
        ws.close(4000)


def test_a_record_page_prepares_an_arena_that_is_no_session_and_does_not_leak(
    tmp_path: Path,
) -> None:
    """Opening /record/<variant> starts the arena process and builds a spare arena there
    (backend.teleop.hub.TeleopHub.prepare), before any WebSocket: no session, nothing stored,
    and however often pages open, one process whose memory and descriptors stay put."""
    served = _serve(tmp_path / "data")
    teleop = next(served)
    try:
        headers = {"Authorization": f"Bearer {teleop.tokens['contractor']}"}

        def open_page(variant: str) -> None:
            page = httpx.get(f"{teleop.url}/record/{variant}", headers=headers, timeout=30)
            assert page.status_code == 200, page.text

        assert teleop.arena_pids() == []
        open_page(VARIANT)
        deadline = time.monotonic() + 10
        while not teleop.arena_pids() and time.monotonic() < deadline:
            time.sleep(0.05)
        (pid,) = teleop.arena_pids()  # started by the page, before any WebSocket
        for variant in sim.VARIANTS:
            open_page(variant)
        # The arena handles its messages in order: a session's first frame means every
        # prepare sent before it is done.
        _session_and_discard(teleop, VARIANT)
        before = _rss_and_fds(pid)
        for _ in range(5):
            for variant in sim.VARIANTS:
                open_page(variant)
        _session_and_discard(teleop, VARIANT)
        after = _rss_and_fds(pid)
        assert teleop.arena_pids() == [pid]
        assert after[1] == before[1], f"open descriptors {before[1]} -> {after[1]}"
        grew = (after[0] - before[0]) / 2**20
        assert grew < 8, f"the arena process grew by {grew:.1f} MiB over 30 page opens"
        assert teleop.demonstrations() == []  # prepared arenas and discarded sessions
        # A researcher may not record: the page is refused and prepares nothing.
        refused = httpx.get(
            f"{teleop.url}/record/{VARIANT}",
            headers={"Authorization": f"Bearer {teleop.tokens['researcher']}"},
        )
        assert refused.status_code == 403
    finally:
        served.close()
