"""Simulated people: contractors recording over the teleop WebSocket, sketchers on the queue.

Both talk to the service exactly as the browser does: the recorder sends WASD key states as
5-byte input messages and reads frames back (lockstep mode, so it runs faster than real
time); the sketcher leases a clip from ``/api/v1/sketch-queue/next`` and submits its values
with an ``Idempotency-Key``, retrying until the service acknowledges.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

import sim
from backend.pipeline.client import ServiceClient
from backend.teleop.protocol import decode_frame, encode_input

log = logging.getLogger("request3d.pipeline")


@dataclass
class RecordedEpisode:
    """What the service stored for one simulated contractor's episode."""

    demonstration_id: int
    seed: int
    controller_seed: int
    steps: int
    apples: int
    violations: int


class RecordingMismatch(RuntimeError):
    """The service's arena and the local plan disagree: determinism is broken."""


async def _record(
    ws_url: str,
    token: str,
    variant: str,
    episodes: int,
    *,
    mistake_rate: float,
    explorer_seed: int,
    on_episode: Callable[[RecordedEpisode], None] | None,
) -> list[RecordedEpisode]:
    import websockets

    url = f"{ws_url}/ws/teleop?variant={variant}&mode=lockstep"
    done: list[RecordedEpisode] = []
    plans: dict[int, sim.explorer.ExplorerEpisode] = {}
    current: int | None = None  # the episode being played
    start_seen: int | None = None  # the last episode whose reset frame has arrived
    position = 0  # inputs sent in the current episode
    seq = 0

    async with websockets.connect(
        url, additional_headers={"Authorization": f"Bearer {token}"}, max_size=2**20
    ) as ws:

        async def send_next() -> None:
            nonlocal position, seq
            masks = plans[current].masks
            if position < len(masks):
                seq += 1
                await ws.send(encode_input(seq, masks[position]))
                position += 1

        async def begin(number: int) -> None:
            nonlocal current, position
            current, position = number, 0
            await send_next()

        hello = json.loads(await ws.recv())
        if hello.get("type") != "hello" or hello.get("mode") != "lockstep":
            raise RecordingMismatch(f"unexpected first message {hello!r}")
        while len(done) < episodes:
            message = await asyncio.wait_for(ws.recv(), timeout=120)
            if isinstance(message, str):
                event = json.loads(message)
                if event["type"] == "episode_start":
                    # Plan the episode the explorer would play in this arena; the server's
                    # controller, seeded the same, turns the keys into the same actions.
                    number = int(event["episode"])
                    plans[number] = await asyncio.to_thread(
                        sim.explorer.run_episode,
                        variant,
                        int(event["seed"]),
                        mistake_rate=mistake_rate,
                        controller_seed=int(event["controller_seed"]),
                        explorer_seed=explorer_seed + number,
                    )
                    if start_seen == number:
                        await begin(number)
                elif event["type"] == "episode_end":
                    done.append(_check_stored(event, plans.pop(int(event["episode"]))))
                    if on_episode is not None:
                        on_episode(done[-1])
                continue
            header, _ = decode_frame(message)
            if header.episode_start:
                start_seen = header.episode
                if header.episode in plans:
                    await begin(header.episode)
            elif header.episode_end:
                current = None  # its episode_end text follows once it is stored
            elif current == header.episode:
                if header.step != position:
                    raise RecordingMismatch(f"frame for step {header.step}, expected {position}")
                await send_next()
    return done


def _check_stored(event: dict[str, Any], plan: Any) -> RecordedEpisode:
    """The stored episode, checked against the local plan."""
    if not event.get("stored"):
        raise RecordingMismatch(f"episode not stored: {event.get('error')}")
    expected = (plan.actions.shape[0], plan.violations)
    if (event["steps"], event["violations"]) != expected:
        raise RecordingMismatch(
            f"service recorded {event['steps']} steps and {event['violations']} violations; "
            f"the local plan has {expected}"
        )
    return RecordedEpisode(
        demonstration_id=int(event["demonstration_id"]),
        seed=int(event["seed"]),
        controller_seed=int(plan.controller_seed),
        steps=int(event["steps"]),
        apples=int(event["apples"]),
        violations=int(event["violations"]),
    )


def record_demonstrations(
    base_url: str,
    token: str,
    variant: str,
    episodes: int,
    *,
    mistake_rate: float,
    explorer_seed: int = 0,
    on_episode: Callable[[RecordedEpisode], None] | None = None,
) -> list[RecordedEpisode]:
    """One simulated contractor records ``episodes`` demonstrations of ``variant``."""
    ws_url = "ws" + base_url[len("http") :] if base_url.startswith("http") else base_url
    return asyncio.run(
        _record(
            ws_url,
            token,
            variant,
            episodes,
            mistake_rate=mistake_rate,
            explorer_seed=explorer_seed,
            on_episode=on_episode,
        )
    )


class ClipOracle:
    """Ground truth for an imagined clip: replay its actions in the real arena.

    A clip starts from a held-out demonstration's first ``prefix_frames`` real frames, so the
    demonstration's first ``prefix_frames - 1`` actions and then the clip's give the infos the
    simulated sketcher labels (``sim.clip_infos``, then ``sim.oracle_sketch_clip``).
    """

    def __init__(self, reader: ServiceClient) -> None:
        self.reader = reader
        self._demos: dict[int, tuple[str, int, np.ndarray]] = {}
        self._lock = threading.Lock()

    def _demonstration(self, demo_id: int) -> tuple[str, int, np.ndarray]:
        with self._lock:
            if demo_id in self._demos:
                return self._demos[demo_id]
        meta = self.reader.get(f"/api/v1/demonstrations/{demo_id}")
        raw = self.reader.download(f"/api/v1/demonstrations/{demo_id}/trajectory.npz")
        with np.load(io.BytesIO(raw)) as z:
            actions = np.asarray(z["actions"], dtype=np.float32)
        entry = (meta["variant"], int(meta["seed"]), actions)
        with self._lock:
            self._demos[demo_id] = entry
        return entry

    def infos(self, clip: dict[str, Any]) -> list[dict[str, Any]]:
        """The real arena's infos, one per clip frame."""
        provenance = clip["provenance"]
        start = provenance["start_state"]
        demo_id = int(str(start["trajectory"]).split("/")[-1].removesuffix(".npz"))
        prefix = int(start["prefix_frames"])
        clip_actions = np.asarray(provenance["actions"], dtype=np.float32).reshape(-1, 2)
        variant, seed, demo_actions = self._demonstration(demo_id)
        return sim.clip_infos(variant, seed, demo_actions[: prefix - 1], clip_actions)


class Sketcher:
    """One simulated contractor sketching clips from the queue with the oracle sketcher."""

    def __init__(
        self,
        contractor: ServiceClient,
        oracle: ClipOracle,
        *,
        noise: float,
        seed: int,
    ) -> None:
        self.contractor = contractor
        self.oracle = oracle
        self.noise = noise
        self.rng = np.random.default_rng(seed)

    def sketch_next(self) -> int | None:
        """Sketch one clip from the queue; returns its id, or None when the queue is empty."""
        assignment = self.contractor.get("/api/v1/sketch-queue/next")
        if assignment is None:
            return None
        started = time.monotonic()
        clip = self.oracle.reader.get(f"/api/v1/clips/{assignment['clip_id']}")
        infos = self.oracle.infos(clip)
        values = sim.oracle_sketch_clip(infos, noise=self.noise, seed=self.rng)
        values = [float(np.clip(v, -1.0, 1.0)) for v in values]
        body = {"values": values, "time_spent_s": round(time.monotonic() - started, 3)}
        # The same key on every retry: the service stores one sketch however often we send.
        key = uuid.uuid4().hex
        self.contractor.post(assignment["submit_url"], body, headers={"Idempotency-Key": key})
        return int(assignment["clip_id"])
