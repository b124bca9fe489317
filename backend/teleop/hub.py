"""The web process's side of teleop: arena processes, and one channel per client.

A channel holds what the arena sent for one client until the WebSocket sender takes it. For
real-time sessions its frame buffer is a *latest-frame slot*: a frame that arrives before
the previous one was sent replaces it, so a slow client gets fewer, fresh frames and never
holds up the arena. The first and last frame of an episode are never replaced (clients
mark episode boundaries by them), so the buffer holds at most those plus one. Text
messages (``episode_end``) are never dropped. Lockstep sessions keep every frame; they
send one input per frame, which bounds the queue.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
import subprocess
import sys
from collections import deque
from typing import Any

from backend.core.config import Settings
from backend.teleop import ipc
from backend.teleop.journal import EpisodeJournal, salvage
from backend.teleop.protocol import FLAG_EPISODE_END, FLAG_EPISODE_START, INPUT

log = logging.getLogger("request3d.teleop")

_BOUNDARY = FLAG_EPISODE_START | FLAG_EPISODE_END  # header byte 1: never dropped


class Channel:
    """What the arena sent for one client, waiting to be sent."""

    def __init__(self, sid: int, *, lockstep: bool, journal: EpisodeJournal | None = None) -> None:
        self.sid = sid
        self.lockstep = lockstep
        self.journal = journal  # the episode in progress, kept in case the arena dies
        self.frames: deque[bytes] = deque()
        self.texts: deque[str] = deque()
        self.dropped = 0
        self.ended: tuple[int, str] | None = None
        self.wakeup = asyncio.Event()
        self.sent = asyncio.Event()
        self.sent_seq = 0
        self.discard = False  # the client closed with CLOSE_DISCARD: do not store the episode

    def put_frame(self, data: bytes) -> None:
        frames = self.frames
        if not self.lockstep and frames and not frames[-1][1] & _BOUNDARY:
            frames.pop()  # stale: replaced before it could be sent
            self.dropped += 1
        frames.append(data)
        self.wakeup.set()

    def put_text(self, text: str) -> None:
        self.texts.append(text)
        self.wakeup.set()

    def end(self, code: int, reason: str) -> None:
        if self.ended is None:
            self.ended = (code, reason)
        self.wakeup.set()
        self.sent.set()


class ArenaProcess:
    """One ``python -m backend.teleop.arena`` child and the socket to it."""

    def __init__(
        self, settings: Settings, storage: tuple[Any, Any] | None = None, core: int | None = None
    ) -> None:
        self.settings = settings
        self.storage = storage  # (sessionmaker, artifact store): where a dead one's episodes go
        self.core = core  # the CPU core it is pinned to (teleop_pin_cores), else None
        self.channels: dict[int, Channel] = {}
        # Sessions whose client left while the arena stores their episodes: sid -> journal,
        # until the arena's episode_end for each passes (backend.teleop.journal).
        self.leaving: dict[int, EpisodeJournal] = {}
        self.process: subprocess.Popen[bytes] | None = None
        self.writer: asyncio.StreamWriter | None = None
        self.alive = False
        self.closing = False  # we closed it: it stores its own episodes

    async def start(self) -> None:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        for sock in (ours, theirs):
            # Room for a second or more of frames: a web process that stalls briefly (GC,
            # a busy core) must not block the arena's sends and so its physics.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        try:
            # Started from the event loop's thread, which lives as long as the server, so the
            # child's PR_SET_PDEATHSIG does not fire early.
            self.process = subprocess.Popen(
                [sys.executable, "-m", "backend.teleop.arena", str(theirs.fileno())],
                pass_fds=[theirs.fileno()],
                stdin=subprocess.DEVNULL,
                env={**os.environ, "REQUEST3D_LOG_LEVEL": self.settings.log_level},
            )
        finally:
            theirs.close()
        if self.core is not None:
            os.sched_setaffinity(self.process.pid, {self.core})
        reader, self.writer = await asyncio.open_unix_connection(sock=ours)
        config = {
            "database_url": self.settings.resolved_database_url,
            "artifacts_dir": str(self.settings.resolved_artifacts_dir),
            "tick_hz": self.settings.teleop_tick_hz,
            "jpeg_quality": self.settings.teleop_jpeg_quality,
            "spare_arena_seconds": self.settings.teleop_spare_arena_seconds,
        }
        self.writer.write(ipc.pack(ipc.CONFIG, 0, json.dumps(config).encode()))
        self.alive = True
        self._reader_task = asyncio.get_running_loop().create_task(self._read(reader))

    def send(self, kind: int, sid: int, payload: bytes = b"") -> None:
        if self.alive and self.writer is not None:
            self.writer.write(ipc.pack(kind, sid, payload))

    async def _read(self, reader: asyncio.StreamReader) -> None:
        try:
            while True:
                prefix = await reader.readexactly(ipc.PREFIX_BYTES)
                length, kind, sid = ipc.PREFIX.unpack(prefix)
                payload = await reader.readexactly(length - ipc.BODY_PREFIX)
                channel = self.channels.get(sid)
                if channel is None:
                    # The client left; e.g. its last episode_end, which closes its journal.
                    leaving = self.leaving.get(sid)
                    if leaving is not None and kind == ipc.TEXT:
                        leaving.text(payload.decode())
                        if not leaving.pending():
                            del self.leaving[sid]
                    continue
                if kind == ipc.FRAME:
                    if channel.journal is not None:
                        channel.journal.frame(payload)
                    channel.put_frame(payload)
                elif kind == ipc.TEXT:
                    text = payload.decode()
                    if channel.journal is not None:
                        channel.journal.text(text)
                    channel.put_text(text)
                elif kind == ipc.EPISODE:
                    if channel.journal is not None:
                        seeds = json.loads(payload)
                        channel.journal.started(
                            int(seeds["episode"]), int(seeds["seed"]), int(seeds["controller_seed"])
                        )
                elif kind == ipc.END:
                    info = json.loads(payload)
                    channel.end(int(info.get("code", 1011)), str(info.get("reason", "")))
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            self.alive = False
            log.warning("teleop: an arena process exited; its sessions end")
            loop = asyncio.get_running_loop()
            salvaging = not self.closing and self.storage is not None
            for channel in list(self.channels.values()):
                episodes = channel.journal.pending() if channel.journal is not None else []
                if episodes and salvaging:
                    loop.create_task(self._salvage(channel.journal, episodes, channel))
                else:
                    channel.end(1011, "the arena process stopped")
            if salvaging:
                for journal in self.leaving.values():
                    loop.create_task(self._salvage(journal, journal.pending(), None))

    async def _salvage(
        self, journal: EpisodeJournal, episodes: list[Any], channel: Channel | None
    ) -> None:
        """Store the episodes a dead arena had not stored, then end the channel (if the client
        is still there: it gets each ``episode_end`` first)."""
        assert self.storage is not None
        try:
            for episode in episodes:
                message = await asyncio.to_thread(
                    salvage,
                    *self.storage,
                    variant=journal.variant,
                    user_id=journal.user_id,
                    episode=episode,
                )
                journal.forget(episode.number)  # stored, or the error was reported
                if channel is not None:
                    channel.put_text(json.dumps(message))
        finally:
            if channel is not None:
                channel.end(1011, "the arena process stopped")

    def close(self) -> None:
        self.alive = False
        self.closing = True
        if self.writer is not None:
            self.writer.close()

    def reap(self) -> None:
        """Collect the exit status of a dead arena process (no zombie left behind)."""
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait()


class TeleopHub:
    """The arena processes of this server and the sessions on them."""

    def __init__(self, settings: Settings, storage: tuple[Any, Any] | None = None) -> None:
        self.settings = settings
        self.storage = storage  # (sessionmaker, artifact store), see ArenaProcess
        self.processes: list[ArenaProcess] = []
        self.lock = asyncio.Lock()
        self.next_sid = 1
        self.where: dict[int, ArenaProcess] = {}

    @property
    def size(self) -> int:
        return self.settings.teleop_processes or os.cpu_count() or 1

    @property
    def sessions(self) -> int:
        return len(self.where)

    async def _choose(self) -> ArenaProcess:
        """The process for the next session (hold ``self.lock``): one with no session if any,
        else a new one while there are fewer than ``size``, else the least busy."""
        for dead in [p for p in self.processes if not p.alive]:
            dead.reap()
        self.processes = [p for p in self.processes if p.alive]
        free = [p for p in self.processes if not p.channels]
        if free:
            return free[0]
        if len(self.processes) < self.size:
            process = ArenaProcess(self.settings, self.storage, self._core())
            await process.start()
            self.processes.append(process)
            return process
        return min(self.processes, key=lambda p: len(p.channels))

    def _core(self) -> int | None:
        """The core for a new arena process: with ``teleop_pin_cores``, the first of this
        server's cores that no live arena process has (round robin once all have one)."""
        if not self.settings.teleop_pin_cores or not hasattr(os, "sched_setaffinity"):
            return None
        cores = sorted(os.sched_getaffinity(0))
        taken = [p.core for p in self.processes]
        free = [c for c in cores if c not in taken]
        return free[0] if free else cores[len(self.processes) % len(cores)]

    async def prepare(self, variant: str) -> None:
        """Get the next session's arena ready before it is asked for (a record page opened).

        Starting an arena process (Python, MuJoCo, the GL context) is most of the wait before
        a session's first frame; building an arena in a warm process takes milliseconds. So
        this starts the process the next :meth:`open` will choose and has it build one spare
        arena of ``variant`` (none if it has one already). A spare is no session: it takes no
        place in ``teleop_max_sessions``, records nothing, and is closed after
        ``teleop_spare_arena_seconds`` unused. Every process busy: nothing to gain (the arena
        is built in a warm process at open), and building would stall their sessions' ticks.
        """
        try:
            async with self.lock:
                process = await self._choose()
                if process.channels:
                    return
        except OSError:  # no process could start: the session's own open reports it
            log.exception("teleop: could not start an arena process ahead of a session")
            return
        process.send(ipc.PREPARE, 0, json.dumps({"variant": variant}).encode())

    async def open(
        self,
        *,
        variant: str,
        mode: str,
        user_id: int,
        episodes_recorded: int,
        on_fall: str = "continue",
    ) -> Channel:
        """Start a session on an arena process (see :meth:`_choose`; started lazily)."""
        async with self.lock:
            process = await self._choose()
            sid = self.next_sid
            self.next_sid += 1
        journal = EpisodeJournal(variant=variant, user_id=user_id)
        channel = Channel(sid, lockstep=mode == "lockstep", journal=journal)
        process.channels[sid] = channel
        self.where[sid] = process
        spec: dict[str, Any] = {
            "variant": variant,
            "mode": mode,
            "user_id": user_id,
            "episodes_recorded": episodes_recorded,
            "on_fall": on_fall,
        }
        process.send(ipc.OPEN, sid, json.dumps(spec).encode())
        return channel

    def input(self, channel: Channel, data: bytes) -> None:
        """Forward a checked input message."""
        process = self.where.get(channel.sid)
        if process is not None:
            if channel.journal is not None:
                channel.journal.input(*INPUT.unpack(data))
            process.send(ipc.INPUT, channel.sid, data)

    def close(self, channel: Channel) -> None:
        """The client left: the arena stores what was recorded, flagged incomplete (unless
        the client asked to discard it)."""
        process = self.where.pop(channel.sid, None)
        if process is not None:
            process.send(ipc.CLOSE, channel.sid, b"discard" if channel.discard else b"")
            process.channels.pop(channel.sid, None)
            journal = channel.journal
            if journal is not None:
                if channel.discard:
                    journal.discard()
                if journal.pending():
                    process.leaving[channel.sid] = journal  # until the arena has stored them

    def journals(self) -> list[tuple[int, EpisodeJournal]]:
        """(session id, journal) of every session whose episodes the arenas have not all
        stored: the open ones and those whose client left a moment ago."""
        out: list[tuple[int, EpisodeJournal]] = []
        for process in self.processes:
            out += [(sid, c.journal) for sid, c in process.channels.items() if c.journal]
            out += list(process.leaving.items())
        return out

    def shutdown(self) -> None:
        """Close the sockets; the arena processes store open episodes and exit."""
        for process in self.processes:
            process.close()


def hub_of(state: Any) -> TeleopHub:
    """The app's hub (``app.state.teleop_hub``), made on first use."""
    hub = getattr(state, "teleop_hub", None)
    if hub is None:
        hub = state.teleop_hub = TeleopHub(state.settings, (state.sessionmaker, state.artifacts))
    return hub
