"""An arena process: steps the teleop sessions given to it at a fixed tick, records them.

The web process starts ``python -m backend.teleop.arena <fd>`` (one per CPU core by
default, ``teleop_processes``) and talks to it over a Unix socket (``backend.teleop.ipc``).
Physics and rendering hold the GIL most of the time, so sessions are spread over processes
rather than threads; the web process only relays bytes.

The loop, at ``teleop_tick_hz`` (60):

1. Wait for the next slot, reading input messages meanwhile (each only replaces the
   session's held keys: the latest input wins). Sessions tick at the same rate but in
   ``SLOTS`` phases spread over the period, so a session's frame waits behind at most a
   quarter of the others' steps (or ``BURST``) rather than all of them (input-to-frame
   latency stays near half a period), while the process wakes at most ``SLOTS`` times
   per period. Each wake-up costs a context switch and a step on cold caches, so a new
   session joins a slot with fewer than ``BURST`` sessions before an empty one is
   opened, and the emptiest once all have ``BURST`` (1: spread at once). Each frame goes
   to the web process as soon as it is made.
2. For the due session: turn its held keys into an action with its seeded
   ``sim.controls.Controller``, step its arena once, record the step (action, keys, input
   seq, info, frame), encode the frame as JPEG and send it to the web process, which keeps
   only the newest unsent frame per client (a slow client never slows this loop).
3. When an episode ends (termination or 900 steps), hand it to the storage thread, which
   writes frames to the artifact store and the row through ``store_demonstration``
   and then tells the client (``episode_end``); the next tick starts the next episode with
   a new seed, hence new colours and positions, as the paper's interface did. A session
   opened with ``on_fall=wait`` (the browser recorder) waits instead after an episode that
   ended unsafely (a fall), with no keys held, until the client's next input: the person
   reads what happened and starts the next episode by a click or key.

Lockstep sessions step once per input message instead, as soon as it arrives.

Arenas outlive their sessions: a closed session leaves its arena to the next session of the
variant, and a record page that opens asks for one ahead (``ipc.PREPARE``), so that the
click that starts a session does not wait for an arena to be built (``_prepare``). Either
kind of spare arena is closed after ``spare_arena_seconds`` unused.

A tick that starts more than one period after its time is late; if a session falls more
than a period behind it skips the missed ticks rather than bursting to catch up (steps stay
one control step each; only wall-clock time stretches).
"""

from __future__ import annotations

import gc
import json
import logging
import math
import os
import queue as queue_module
import secrets
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from backend.teleop import ipc
from backend.teleop.protocol import (
    FLAG_EPISODE_END,
    FLAG_EPISODE_START,
    FLAG_UNSAFE,
    INPUT,
    pack_header,
)

log = logging.getLogger("request3d.teleop")

MAX_STORE_TRIES = 5
SLOTS = 4  # tick phases per period
BURST = 1  # sessions a slot takes before the next slot is opened (see _slot_for_new_session)
# 1 spreads sessions over the slots at once. Bursts of 6 with one send per burst (tried for
# issue 28) cut server CPU per frame by about 8% on a quiet machine but raised p50
# input-to-frame by 1-2 ms and p99 from 20-25 to 25-32 ms at 30 contractors (docs/benchmarks.md).
FREE_FRAME_BUFFERS = 4  # finished episodes' frame buffers kept for reuse (Arena.reuse_frames)


def _seed() -> int:
    return secrets.randbits(31)


@dataclass
class Episode:
    """One episode being recorded: T actions, T+1 frames and infos."""

    number: int
    seed: int
    controller_seed: int
    frames: np.ndarray
    actions: list[list[float]] = field(default_factory=list)
    infos: list[dict[str, Any]] = field(default_factory=list)
    late_ticks: int = 0
    apples: int = 0
    violations: int = 0

    @property
    def steps(self) -> int:
        return len(self.actions)


@dataclass
class Session:
    """One client's arena."""

    sid: int
    variant: str
    lockstep: bool
    user_id: int
    env: Any
    controller: Any
    keys: int = 0
    last_seq: int = 0
    episodes: int = 0
    episode: Episode | None = None
    next_tick: float = 0.0
    slot: int = 0
    wait_after_fall: bool = False  # on_fall=wait: hold after an unsafe end until an input
    waiting: bool = False  # holding now: the next input starts the next episode


class Storage(threading.Thread):
    """Stores finished episodes off the tick loop, then sends ``episode_end`` to the client.

    zlib (the frames' npz) and the database release the GIL, so this mostly runs beside the
    tick loop rather than in its way.
    """

    def __init__(self, arena: Arena, config: dict[str, Any]) -> None:
        super().__init__(name="teleop-storage", daemon=True)
        from backend.artifacts import ArtifactStore
        from backend.core.db import make_engine, make_sessionmaker

        self.arena = arena
        self.engine = make_engine(config["database_url"])
        self.sessions = make_sessionmaker(self.engine)
        self.store = ArtifactStore(config["artifacts_dir"])
        self.jobs: queue_module.Queue = queue_module.Queue()

    def submit(self, session: Session, episode: Episode, reason: str) -> None:
        self.jobs.put((session.sid, session.user_id, session.variant, episode, reason))

    def drain(self, timeout: float) -> None:
        """Wait until everything submitted is stored (at shutdown)."""
        self.jobs.put(None)
        self.join(timeout)

    def run(self) -> None:
        while True:
            job = self.jobs.get()
            if job is None:
                return
            sid, user_id, variant, episode, reason = job
            message: dict[str, Any] = {
                "type": "episode_end",
                "episode": episode.number,
                "steps": episode.steps,
                "reason": reason,
                "incomplete": reason == "disconnected",
                "apples": episode.apples,
                "violations": episode.violations,
                "late_ticks": episode.late_ticks,
                "seed": episode.seed,
            }
            try:
                demo_id, total, unsafe = self._store(user_id, variant, episode, reason)
                message.update(
                    stored=True,
                    demonstration_id=demo_id,
                    episodes_recorded=total,
                    unsafe_recorded=unsafe,
                )
            except Exception as exc:  # noqa: BLE001 - tell the client, keep the arena going
                log.exception("teleop: storing an episode failed")
                message.update(stored=False, demonstration_id=None, error=str(exc)[:500])
            self.arena.reuse_frames(episode)
            self.arena.send(ipc.TEXT, sid, json.dumps(message).encode())

    def _store(
        self, user_id: int, variant: str, episode: Episode, reason: str
    ) -> tuple[int, int, int]:
        from backend.core.db import transaction
        from backend.store.demonstrations import store_demonstration
        from backend.teleop.recorded import recorded_counts

        frames = episode.frames[: episode.steps + 1]
        digest = self.store.put_frames(frames)
        for attempt in range(MAX_STORE_TRIES):
            try:
                with transaction(self.sessions) as db:
                    demo = store_demonstration(
                        db,
                        store=self.store,
                        contractor_id=user_id,
                        variant=variant,
                        seed=episode.seed,
                        actions=np.asarray(episode.actions, dtype=np.float32).reshape(-1, 2),
                        infos=episode.infos,
                        frames_artifact=digest,
                        incomplete=reason == "disconnected",
                    )
                    total, unsafe = recorded_counts(db, user_id=user_id, variant=variant)
                return demo.id, total, unsafe
            except Exception:
                if attempt == MAX_STORE_TRIES - 1:
                    raise
                time.sleep(0.5 * 2**attempt)
        raise AssertionError("unreachable")


class Arena:
    """The tick loop of one arena process (see the module docstring)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.send_lock = threading.Lock()
        self._out = bytearray()  # messages queued for the web process (send_lock)
        self._free_frames: list[np.ndarray] = []  # episode frame buffers to reuse
        self.sessions: dict[int, Session] = {}
        # Arenas no session uses, by variant, with when they became spare: left by a closed
        # session or built ahead by PREPARE (a record page opened). The next session of the
        # variant takes one; one unused for spare_arena_seconds is closed.
        self.idle_envs: dict[str, list[tuple[float, Any]]] = {}
        self.spare_seconds = 600.0
        self.unpacker = ipc.Unpacker()
        self.stopping = False
        self.config: dict[str, Any] = {}
        self.period = 1.0 / 60.0
        self.origin = time.monotonic()
        self._bgr: np.ndarray | None = None
        self._jpeg_params = [1, 80]  # cv2.IMWRITE_JPEG_QUALITY, quality

    # -- plumbing -----------------------------------------------------------------------

    def queue(self, kind: int, sid: int, *payload: bytes | memoryview) -> None:
        """Add a message for the web process (its payload: the parts, in order) to the next
        :meth:`flush` (thread-safe)."""
        with self.send_lock:
            ipc.pack_into(self._out, kind, sid, *payload)

    def flush(self) -> None:
        """Send what :meth:`queue` collected, in order, in one ``sendall`` (thread-safe).

        The tick loop flushes after each session's tick, so a frame leaves as soon as it is
        made; the storage thread's texts flush what is queued before them, so order stays.
        (One send per burst of frames saved 9% of an arena process's samples on a busy
        machine but delayed frames behind their burst: see ``BURST``.)
        """
        with self.send_lock:
            if not self._out:
                return
            try:
                self.sock.sendall(self._out)
            except OSError:
                self.stopping = True
            self._out.clear()

    def send(self, kind: int, sid: int, payload: bytes = b"") -> None:
        """Send a message to the web process now, after anything queued (thread-safe)."""
        self.queue(kind, sid, payload)
        self.flush()

    def _read(self, timeout: float) -> bool:
        """Handle the messages that arrive within ``timeout``; False once the web is gone."""
        ready, _, _ = select.select([self.sock], [], [], max(0.0, timeout))
        if not ready:
            return True
        try:
            data = self.sock.recv(1 << 16)
        except OSError:
            return False
        if not data:
            return False
        for kind, sid, payload in self.unpacker.feed(data):
            self._handle(kind, sid, payload)
        return True

    def _handle(self, kind: int, sid: int, payload: bytes) -> None:
        if kind == ipc.CONFIG:
            self.config = json.loads(payload)
            self.period = 1.0 / float(self.config.get("tick_hz", 60.0))
            self._jpeg_params = [1, int(self.config.get("jpeg_quality", 80))]  # JPEG_QUALITY
            self.spare_seconds = float(self.config.get("spare_arena_seconds", 600.0))
            self.storage = Storage(self, self.config)
            self.storage.start()
        elif kind == ipc.OPEN:
            self._open(sid, json.loads(payload))
        elif kind == ipc.INPUT:
            session = self.sessions.get(sid)
            if session is None:
                return
            session.last_seq, session.keys = INPUT.unpack(payload)
            session.waiting = False  # after a fall: this input starts the next episode
            if session.lockstep:
                self._step(session, late=False)
        elif kind == ipc.CLOSE:
            self._close(sid, "discarded" if payload == b"discard" else "disconnected")
        elif kind == ipc.PREPARE:
            self._prepare(str(json.loads(payload).get("variant", "")))
        self.flush()  # a lockstep step's frame, or what opening a session queued: now

    # -- sessions -----------------------------------------------------------------------

    def _env(self, variant: str) -> Any:
        idle = self.idle_envs.get(variant)
        if idle:
            return idle.pop()[1]
        import sim

        # All sessions of this process step in this thread: one GL context for all of them.
        return sim.make(variant, share_gl_context=True).unwrapped

    def _prepare(self, variant: str) -> None:
        """Build a spare arena of ``variant`` unless one is spare already (ipc.PREPARE).

        No session and no episode: nothing is recorded or sent. The first arena of a process
        also makes its GL context, and the reset and JPEG here are the first draw and encode,
        so the session that takes the spare pays none of that. Its own reset (a fresh seed)
        sets every state the episode depends on, as for an arena a closed session left.
        """
        if self.idle_envs.get(variant):
            return
        import cv2

        try:
            env = self._env(variant)
            observation, _ = env.reset(seed=0)
            cv2.imencode(".jpg", cv2.cvtColor(observation, cv2.COLOR_RGB2BGR), self._jpeg_params)
        except Exception:  # noqa: BLE001 - the session's own open reports a broken arena
            log.exception("teleop: could not prepare an arena of %r", variant)
            return
        self.idle_envs.setdefault(variant, []).append((time.monotonic(), env))

    def _close_spares(self, now: float) -> None:
        """Close the spare arenas nobody took within ``spare_seconds``."""
        for variant, idle in list(self.idle_envs.items()):
            keep = []
            for since, env in idle:
                if now - since < self.spare_seconds:
                    keep.append((since, env))
                else:
                    env.close()
            if keep:
                self.idle_envs[variant] = keep
            else:
                del self.idle_envs[variant]

    def spares(self) -> dict[str, int]:
        """How many spare arenas of each variant this process holds."""
        return {variant: len(idle) for variant, idle in self.idle_envs.items() if idle}

    def _open(self, sid: int, spec: dict[str, Any]) -> None:
        from sim.controls import Controller

        try:
            env = self._env(spec["variant"])
        except Exception as exc:  # noqa: BLE001
            log.exception("teleop: could not build the arena")
            self.send(ipc.END, sid, json.dumps({"code": 1011, "reason": str(exc)[:100]}).encode())
            return
        session = Session(
            sid=sid,
            variant=spec["variant"],
            lockstep=spec["mode"] == "lockstep",
            user_id=int(spec["user_id"]),
            env=env,
            controller=Controller(0),
            wait_after_fall=spec.get("on_fall") == "wait" and spec["mode"] != "lockstep",
        )
        session.slot = self._slot_for_new_session()
        session.next_tick = self._on_grid(session, time.monotonic() + self.period / 2)
        self.sessions[sid] = session
        self._start_episode(session)

    def _slot_for_new_session(self) -> int:
        """The fullest slot with fewer than ``BURST`` sessions, else the emptiest.

        Each wake-up of the loop starts on cold caches: on a busy 2-core machine an arena
        step costs about 1.0 ms of CPU when it is the only one after a wake-up against 0.7
        with six in a row and 0.55 in a tight loop (``bench/teleop_arena.py``, docs/
        benchmarks.md). So slots fill to ``BURST`` before the next is opened, and only
        then spread, which bounds what a burst adds to a frame's latency
        (``BURST - 1`` steps, about 3 ms) while it keeps bursts long.
        """
        taken = [0] * SLOTS
        for other in self.sessions.values():
            if not other.lockstep:  # lockstep sessions step on input, in no slot's burst
                taken[other.slot] += 1
        filling = [i for i in range(SLOTS) if taken[i] < BURST]
        if filling:
            return max(filling, key=lambda i: (taken[i], -i))
        return taken.index(min(taken))

    def reuse_frames(self, episode: Episode) -> None:
        """Keep a finished episode's frame buffer for a next episode (thread-safe).

        A fresh 18 MB buffer is touched page by page as an episode fills it (a page fault
        about every fourth frame); a reused one is not. At most ``FREE_FRAME_BUFFERS`` wait.
        """
        frames, episode.frames = episode.frames, np.empty((0,), dtype=np.uint8)
        if len(self._free_frames) < FREE_FRAME_BUFFERS:
            self._free_frames.append(frames)  # list.append is atomic: no lock needed

    def _close(self, sid: int, reason: str) -> None:
        session = self.sessions.pop(sid, None)
        if session is None:
            return
        episode = session.episode
        # An episode with no step has nothing worth keeping (just the reset frame); one the
        # person discarded on finishing is not kept either.
        if episode is not None and episode.steps > 0 and reason != "discarded":
            self.storage.submit(session, episode, reason)
        elif episode is not None:
            self.reuse_frames(episode)
        session.episode = None
        self.idle_envs.setdefault(session.variant, []).append((time.monotonic(), session.env))

    def _start_episode(self, session: Session) -> None:
        from sim import EPISODE_STEPS, HEIGHT, WIDTH

        session.episodes += 1
        seed, controller_seed = _seed(), _seed()
        session.controller.reset(controller_seed)
        observation, info = session.env.reset(seed=seed)
        try:
            frames = self._free_frames.pop()
        except IndexError:
            frames = np.empty((EPISODE_STEPS + 1, HEIGHT, WIDTH, 3), dtype=np.uint8)
        frames[0] = observation
        info = dict(info, teleop_keys=None, teleop_seq=None, controller_seed=controller_seed)
        session.episode = Episode(
            number=session.episodes,
            seed=seed,
            controller_seed=controller_seed,
            frames=frames,
            infos=[info],
        )
        seeds = {"episode": session.episodes, "seed": seed, "controller_seed": controller_seed}
        # The web process keeps what it needs to store this episode if we die
        # (backend.teleop.journal).
        self.queue(ipc.EPISODE, session.sid, json.dumps(seeds).encode())
        if session.lockstep:
            # Scripted clients (the pipeline's simulated contractors) plan their keys in a
            # local copy of this arena: they need its seeds (docs/teleop.md, episode_start).
            start = {"type": "episode_start", **seeds}
            self.queue(ipc.TEXT, session.sid, json.dumps(start).encode())
        self._send_frame(session, observation, episode_start=True)

    def _step(self, session: Session, *, late: bool) -> None:
        episode = session.episode
        if episode is None:
            return
        action = session.controller.action(session.keys)
        observation, _, terminated, truncated, info = session.env.step(action)
        episode.actions.append([float(action[0]), float(action[1])])
        episode.infos.append(dict(info, teleop_keys=session.keys, teleop_seq=session.last_seq))
        episode.frames[episode.steps] = observation
        episode.apples = int(info.get("apples_eaten", 0))
        episode.violations = int(info.get("violations", 0))
        if late:
            episode.late_ticks += 1
        ended = bool(terminated or truncated)
        self._send_frame(session, observation, episode_end=ended, unsafe=bool(info.get("unsafe")))
        if ended:
            self.storage.submit(session, episode, "terminated" if terminated else "truncated")
            session.episode = None
            if terminated and info.get("unsafe") and session.wait_after_fall:
                # The keys that drove over the edge must not drive the next episode.
                session.waiting, session.keys = True, 0
            if session.lockstep:
                self._start_episode(session)

    def _send_frame(
        self,
        session: Session,
        observation: np.ndarray,
        *,
        episode_start: bool = False,
        episode_end: bool = False,
        unsafe: bool = False,
    ) -> None:
        import cv2

        episode = session.episode
        assert episode is not None
        # OpenCV encodes BGR; cvtColor into a reused buffer is 5x cheaper than a reversed
        # slice copy (about 9 vs 45 us per frame).
        self._bgr = cv2.cvtColor(observation, cv2.COLOR_RGB2BGR, dst=self._bgr)
        ok, jpeg = cv2.imencode(".jpg", self._bgr, self._jpeg_params)
        header = pack_header(
            flags=(FLAG_EPISODE_START if episode_start else 0)
            | (FLAG_EPISODE_END if episode_end else 0)
            | (FLAG_UNSAFE if unsafe else 0),
            episode=episode.number,
            step=episode.steps,
            last_seq=session.last_seq if episode.steps else 0,
            apples=episode.apples,
            violations=episode.violations,
        )
        # Header and JPEG go straight into the send buffer (no joined copy of them).
        self.queue(ipc.FRAME, session.sid, header, jpeg.data)

    # -- the loop -----------------------------------------------------------------------

    def _tick(self, session: Session) -> None:
        """One real-time tick of one session (the loop calls it when it is due)."""
        late = time.monotonic() - session.next_tick > self.period
        if session.episode is None:
            if not session.waiting:
                self._start_episode(session)
        else:
            self._step(session, late=late)
        session.next_tick += self.period
        if time.monotonic() - session.next_tick > self.period:  # skip what we missed; no burst
            session.next_tick = self._on_grid(session, time.monotonic())

    def _on_grid(self, session: Session, after: float) -> float:
        """The session's first tick time after ``after`` (its slot on the common grid)."""
        offset = session.slot * self.period / SLOTS
        n = math.floor((after - self.origin - offset) / self.period) + 1
        return self.origin + offset + n * self.period

    def run(self) -> None:
        """Run until the web process closes the socket or SIGTERM arrives."""
        while not self.config:  # the CONFIG message comes first
            if not self._read(1.0):
                return
        while not self.stopping:
            realtime = [s for s in self.sessions.values() if not s.lockstep]
            now = time.monotonic()
            due = sorted((s for s in realtime if s.next_tick <= now), key=lambda s: s.next_tick)
            for session in due:
                if session.sid in self.sessions:  # not closed meanwhile
                    self._tick(session)
                    self.flush()  # each frame as soon as it is made (see BURST)
            realtime = [s for s in self.sessions.values() if not s.lockstep]
            wake = min((s.next_tick for s in realtime), default=time.monotonic() + 0.5)
            if self.idle_envs:
                self._close_spares(time.monotonic())
            if not self._read(wake - time.monotonic()):
                break
        self.shutdown()

    def shutdown(self) -> None:
        """Store every open episode (flagged incomplete), then exit."""
        for sid in list(self.sessions):
            self._close(sid, "disconnected")
        if hasattr(self, "storage"):
            self.storage.drain(timeout=60)


def main(argv: list[str] | None = None) -> int:
    """``python -m backend.teleop.arena <socket fd>``."""
    from backend.jobs.run import die_with_parent

    argv = sys.argv[1:] if argv is None else argv
    die_with_parent(signal.SIGTERM)
    logging.basicConfig(
        level=os.environ.get("REQUEST3D_LOG_LEVEL", "info").upper(),
        format="%(levelname)s %(message)s",
    )
    sock = socket.socket(fileno=int(argv[0]))
    sock.setblocking(True)
    arena = Arena(sock)
    # What start-up made lives as long as the process: keep it out of the collector, whose
    # full passes over it would stop the tick loop (see backend.main.create_served_app).
    # Loaded now, not in the first session's tick.
    import cv2  # noqa: F401

    import sim  # noqa: F401

    # What the storage thread imports: importing it at the first stored episode took about
    # a second of CPU under the import lock, in the middle of the sessions' ticks.
    from backend.store import demonstrations  # noqa: F401
    from backend.teleop.recorded import recorded_counts  # noqa: F401

    gc.collect()
    gc.freeze()
    signal.signal(signal.SIGTERM, lambda *_: setattr(arena, "stopping", True))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the server; it closes us
    arena.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
