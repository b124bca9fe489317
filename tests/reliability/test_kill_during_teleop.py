"""kill -9 of the server during recorded teleop episodes (lockstep): after a restart every
episode the server acknowledged (``episode_end`` with a ``demonstration_id``) is stored once,
complete and readable; the episodes the kill cut are stored flagged incomplete or not at
all (docs/teleop.md, Recording; docs/reliability.md)."""

from __future__ import annotations

import json
import os
import random
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from sqlalchemy import select
from support import SECRET_KEY
from support.api import users_with_tokens
from support.processes import alive, children
from support.server import start_server, stop_server
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from backend.artifacts import ArtifactStore
from backend.core.db import make_engine, make_sessionmaker
from backend.migrate import upgrade
from backend.tables import Demonstration, Role
from backend.teleop.protocol import decode_frame, encode_input

pytestmark = pytest.mark.slow
RUNS = int(os.environ.get("REQUEST3D_RELIABILITY_RUNS", "1"))
"""How many times each kill test repeats (1 in the suite; docs/reliability.md)."""
CLIENTS = 2
VARIANT = "cliff-small"
MAX_INPUTS = 20_000  # per client: a bound, the kill comes long before


def _seed_users(url: str) -> list[tuple[int, str]]:
    made = users_with_tokens(
        url, [(f"svc{i}", Role.operator, ["teleop:lockstep"]) for i in range(CLIENTS)]
    )
    return [made[f"svc{i}"] for i in range(CLIENTS)]


def _client(ws_url: str, token: str, seed: int, acked: dict, stats: dict) -> None:
    """Drive lockstep episodes until the server goes away; note every acknowledgement."""
    rng = random.Random(seed)
    keys, seq = 0b0001, 0
    try:
        with connect(
            ws_url, additional_headers={"Authorization": f"Bearer {token}"}, open_timeout=60
        ) as ws:
            while seq < MAX_INPUTS:
                message = ws.recv(timeout=30)
                if isinstance(message, str):
                    text = json.loads(message)
                    if text["type"] == "episode_start":
                        stats["started"] += 1
                    elif text["type"] == "episode_end" and text.get("stored"):
                        acked[text["demonstration_id"]] = (text["seed"], text["steps"])
                    continue
                header, _ = decode_frame(message)
                if header.episode_end:
                    continue  # the next episode's reset frame comes by itself
                if seq % 15 == 0:
                    keys = rng.choice([0b0001, 0b0011, 0b1001, 0b0001])
                seq += 1
                ws.send(encode_input(seq, keys))
    except (ConnectionClosed, OSError, TimeoutError):
        return  # the server is gone


@pytest.mark.parametrize("run", range(RUNS))
def test_kill_9_during_recorded_teleop_episodes(
    tmp_path: Path, database_url: str, run: int
) -> None:
    data_dir = tmp_path / "data"
    upgrade(database_url)
    users = _seed_users(database_url)
    env = {"REQUEST3D_SECRET_KEY": SECRET_KEY, "REQUEST3D_TELEOP_PROCESSES": "1"}
    server = start_server(data_dir, database_url=database_url, extra_env=env, args=("--no-worker",))
    ws_url = server.url.replace("http://", "ws://") + f"/ws/teleop?variant={VARIANT}&mode=lockstep"
    acked: dict[int, tuple[int, int]] = {}
    stats = {"started": 0}
    threads = [
        threading.Thread(target=_client, args=(ws_url, token, run * 10 + i, acked, stats))
        for i, (_, token) in enumerate(users)
    ]
    try:
        for t in threads:
            t.start()
        # Kill once a few episodes are acknowledged (bounded), at a random point of the next.
        deadline = time.monotonic() + 45
        while len(acked) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(random.Random(run).uniform(0.1, 1.0))
        arenas = children(server.process.pid, b"backend.teleop.arena")
        server.process.kill()  # SIGKILL mid-episode
        server.process.wait(timeout=30)
        for t in threads:
            t.join(timeout=60)
        # The arena processes get SIGTERM (PR_SET_PDEATHSIG) and store the cut episodes.
        deadline = time.monotonic() + 90
        while any(alive(p) for p in arenas) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(alive(p) for p in arenas), "an arena process outlived its server"
    finally:
        stop_server(server, kill=True)
    acknowledged = dict(acked)
    again = start_server(data_dir, database_url=database_url, extra_env=env, args=("--no-worker",))
    try:
        assert httpx.get(f"{again.url}/healthz", timeout=30).status_code == 200
        engine = make_engine(database_url)
        try:
            with make_sessionmaker(engine)() as s:
                rows = s.scalars(select(Demonstration).order_by(Demonstration.id)).all()
                rows = [
                    (
                        r.id,
                        r.contractor_id,
                        r.seed,
                        r.length,
                        r.incomplete,
                        r.actions,
                        r.frames_artifact,
                        r.infos_artifact,
                    )
                    for r in rows
                ]
        finally:
            engine.dispose()
    finally:
        stop_server(again)
    store = ArtifactStore(data_dir / "artifacts")
    by_id = {r[0]: r for r in rows}
    lost = [d for d in acknowledged if d not in by_id]
    wrong = [
        d
        for d, (seed, steps) in acknowledged.items()
        if d in by_id and (by_id[d][2], by_id[d][3], by_id[d][4]) != (seed, steps, False)
    ]
    keys = [(r[1], r[2]) for r in rows]
    duplicated = len(keys) - len(set(keys))
    half_written = []
    for demo_id, _, _, length, _, actions, frames_artifact, infos_artifact in rows:
        try:
            frames = store.load_frames(frames_artifact)
            infos = store.load_json(infos_artifact)
            ok = (
                frames.shape[0] == length + 1
                and len(infos) == length + 1
                and np.asarray(actions).shape == (length, 2)
            )
        except Exception:  # noqa: BLE001 - a missing or torn artifact
            ok = False
        if not ok:
            half_written.append(demo_id)
    unacknowledged = [r for r in rows if r[0] not in acknowledged]
    incomplete = sum(1 for r in unacknowledged if r[4])
    print(
        f"RELIABILITY kill-teleop run={run} started={stats['started']} "
        f"acknowledged={len(acknowledged)} stored={len(rows)} "
        f"unacknowledged_stored={len(unacknowledged)} (incomplete {incomplete}) "
        f"lost={len(lost)} wrong={len(wrong)} duplicated={duplicated} "
        f"half_written={len(half_written)}"
    )
    assert len(acknowledged) >= 1, "no episode was acknowledged before the kill"
    assert not lost and not wrong and duplicated == 0 and not half_written
    # At most: per client the cut episode (incomplete) and one finished but unacknowledged.
    assert len(unacknowledged) <= 2 * CLIENTS
    assert all(r[4] or r[3] > 0 for r in unacknowledged)
