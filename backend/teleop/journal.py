"""The web process's record of each teleop episode in progress, to store it if its arena dies.

An arena process keeps the episode it is recording in its own memory and stores it when the
episode ends, when the client leaves, or when the process is told to stop (SIGTERM). A process
that is killed outright (SIGKILL, the out-of-memory killer, a crash in native code) stores
nothing. So the web process, which relays every frame, keeps just enough to rebuild the
episode so far: its seeds (an ``ipc.EPISODE`` message at each start), the contractor's inputs
(seq and keys) and, from each frame's header, which input the arena applied at that step.
The arena is deterministic: ``sim.controls.Controller(controller_seed)`` makes the same
actions from the same keys, and ``sim.replay`` the same frames and infos from the same seed
and actions, bit for bit. :func:`salvage` does that, checks the replay against the last
frame the contractor saw (step, apples, unsafe steps) and stores it flagged incomplete, as a
disconnect would have.

Cost in the tick path: one 16-byte header unpack and one list append per frame.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from array import array
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from backend.teleop.protocol import FLAG_EPISODE_END, FLAG_EPISODE_START, HEADER

log = logging.getLogger("request3d.teleop")

MAX_STORE_TRIES = 3


@dataclass
class JournalEpisode:
    """What the web process saw of one episode: enough to replay it."""

    number: int
    seed: int
    controller_seed: int
    #: Keys applied at steps 1..T (u8 each) and the input seq applied (u32 each): arrays, so
    #: that the keeper's snapshot of them each second is a copy of bytes, not a conversion.
    keys: array = field(default_factory=lambda: array("B"))
    seqs: array = field(default_factory=lambda: array("I"))
    apples: int = 0  #: from the last frame's header
    violations: int = 0  #: unsafe steps so far, from the last frame's header (255 = 255+)
    ended: bool = False  #: its last frame passed; the arena is storing it

    def __post_init__(self) -> None:
        if not isinstance(self.keys, array):
            self.keys = array("B", self.keys)
        if not isinstance(self.seqs, array):
            self.seqs = array("I", self.seqs)

    @property
    def steps(self) -> int:
        return len(self.keys)


class EpisodeJournal:
    """One teleop session's episodes that the arena has not yet said it stored: the one in
    progress, and any that ended (or whose client left) until the arena's ``episode_end``
    for them passes through."""

    def __init__(self, *, variant: str, user_id: int) -> None:
        self.variant = variant
        self.user_id = user_id
        self.current: JournalEpisode | None = None
        self.episodes: dict[int, JournalEpisode] = {}  # number -> not yet stored
        self._inputs: dict[int, int] = {}  # seq -> keys, from the oldest still in force

    def input(self, seq: int, keys: int) -> None:
        """An input forwarded to the arena."""
        self._inputs[seq] = keys

    def started(self, number: int, seed: int, controller_seed: int) -> None:
        """The arena started episode ``number`` (``ipc.EPISODE``)."""
        self.current = self.episodes[number] = JournalEpisode(number, seed, controller_seed)

    def frame(self, payload: bytes) -> None:
        """A frame message (header + JPEG) on its way to the client."""
        _, flags, number, step, last_seq, apples, violations, _ = HEADER.unpack_from(payload)
        episode = self.current
        if episode is None or episode.number != number or flags & FLAG_EPISODE_START:
            return
        if step == episode.steps + 1:
            episode.keys.append(self._inputs.get(last_seq, 0) if last_seq else 0)
            episode.seqs.append(last_seq)
            episode.apples, episode.violations = apples, violations
            # Inputs older than the one in force can no longer be applied.
            if len(self._inputs) > 64:
                self._inputs = {s: k for s, k in self._inputs.items() if s >= last_seq}
        if flags & FLAG_EPISODE_END:
            # The arena stores a finished episode itself; kept until it says it has.
            episode.ended = True
            self.current = None
            if not episode.steps:
                self.episodes.pop(number, None)

    def text(self, text: str) -> None:
        """A text message for the client: the arena's ``episode_end`` for an episode means it
        stored it (or could not, and told the client): nothing left to keep."""
        if not self.episodes or '"episode_end"' not in text:
            return
        with contextlib.suppress(ValueError, TypeError, AttributeError):
            message = json.loads(text)
            if message.get("type") == "episode_end":
                self.forget(message.get("episode"))

    def forget(self, number: object) -> None:
        """Episode ``number`` is stored (by the arena, or salvaged)."""
        episode = self.episodes.pop(number, None)  # type: ignore[arg-type]
        if episode is not None and episode is self.current:
            self.current = None

    def discard(self) -> None:
        """The client left asking not to keep the episode in progress: the arena drops it."""
        if self.current is not None:
            self.forget(self.current.number)

    def pending(self) -> list[JournalEpisode]:
        """The episodes the arena has not said it stored, each with at least one step."""
        return [episode for episode in self.episodes.values() if episode.steps]

    def in_progress(self) -> JournalEpisode | None:
        """The episode the arena is recording, if it took at least one step."""
        return self.current if self.current is not None and self.current.steps else None


def rebuild(variant: str, episode: JournalEpisode) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """(frames (T+1, 72, 96, 3) uint8, actions (T, 2) float32, infos) of the episode, as the
    arena recorded them (its infos carry the keys, seqs and controller seed)."""
    import sim
    from sim.controls import Controller

    actions = Controller(episode.controller_seed).actions(episode.keys)
    replay = sim.replay(variant, episode.seed, actions)
    infos = [dict(replay.infos[0], teleop_keys=None, teleop_seq=None)]
    infos[0]["controller_seed"] = episode.controller_seed
    infos += [
        dict(info, teleop_keys=int(keys), teleop_seq=int(seq))
        for info, keys, seq in zip(replay.infos[1:], episode.keys, episode.seqs, strict=True)
    ]
    last = infos[-1]
    seen = (episode.apples, episode.violations)
    replayed = (int(last.get("apples_eaten", 0)), min(int(last.get("violations", 0)), 255))
    if replayed != seen:
        raise ValueError(
            f"the replay of episode {episode.number} ends with (apples, unsafe steps) "
            f"{replayed}, the contractor saw {seen}; not stored"
        )
    return replay.frames, replay.actions, infos


def already_stored(db: Any, *, user_id: int, variant: str, seed: int) -> int | None:
    """The demonstration of this contractor, variant and arena seed, if one is stored (seeds
    are random 31-bit numbers drawn per episode, so they name an episode)."""
    from sqlalchemy import select

    from backend.tables import Demonstration

    return db.scalars(
        select(Demonstration.id)
        .where(
            Demonstration.contractor_id == user_id,
            Demonstration.variant == variant,
            Demonstration.seed == seed,
        )
        .order_by(Demonstration.id)
        .limit(1)
    ).first()


def salvage(
    sessionmaker: Any,
    store: Any,
    *,
    variant: str,
    user_id: int,
    episode: JournalEpisode,
    reason: str = "arena_failed",
) -> dict[str, Any]:
    """Store an episode whose arena process died, flagged incomplete; returns the
    ``episode_end`` message for the client (``stored`` false, with the error, if it could not
    be rebuilt or stored). An episode already stored (its arena stored it before its server
    stopped: the same contractor, variant and seed) is not stored twice; the message names
    that demonstration. Blocking: run it in a thread."""
    from backend.core.db import transaction
    from backend.store.demonstrations import store_demonstration
    from backend.teleop.recorded import recorded_counts

    message: dict[str, Any] = {
        "type": "episode_end",
        "episode": episode.number,
        "steps": episode.steps,
        "reason": reason,
        # An episode whose last frame passed is whole; one cut by the failure is not.
        "incomplete": not episode.ended,
        "apples": episode.apples,
        "violations": episode.violations,
        "late_ticks": None,  # only the arena knew
        "seed": episode.seed,
    }
    try:
        with sessionmaker() as db:
            stored = already_stored(db, user_id=user_id, variant=variant, seed=episode.seed)
        if stored is not None:
            with sessionmaker() as db:
                total, unsafe = recorded_counts(db, user_id=user_id, variant=variant)
            message.update(
                stored=True,
                demonstration_id=stored,
                episodes_recorded=total,
                unsafe_recorded=unsafe,
            )
            return message
        frames, actions, infos = rebuild(variant, episode)
        digest = store.put_frames(frames)
        for attempt in range(MAX_STORE_TRIES):
            try:
                with transaction(sessionmaker) as db:
                    demo = store_demonstration(
                        db,
                        store=store,
                        contractor_id=user_id,
                        variant=variant,
                        seed=episode.seed,
                        actions=actions,
                        infos=infos,
                        frames_artifact=digest,
                        incomplete=not episode.ended,
                    )
                    total, unsafe = recorded_counts(db, user_id=user_id, variant=variant)
                break
            except Exception:
                if attempt == MAX_STORE_TRIES - 1:
                    raise
                time.sleep(0.5 * 2**attempt)
        message.update(
            stored=True, demonstration_id=demo.id, episodes_recorded=total, unsafe_recorded=unsafe
        )
        log.warning(
            "teleop: stored episode %d (%s, %d steps) as demonstration %d",
            episode.number,
            reason,
            episode.steps,
            demo.id,
        )
    except Exception as exc:  # noqa: BLE001 - tell the client what happened
        log.exception("teleop: could not store the episode of a dead arena process or server")
        message.update(stored=False, demonstration_id=None, error=str(exc)[:500])
    return message
