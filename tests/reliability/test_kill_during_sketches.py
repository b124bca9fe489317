"""kill -9 of the server during concurrent sketch submissions: every acknowledged sketch is
stored, retries with the same Idempotency-Key store nothing twice (docs/reliability.md)."""

from __future__ import annotations

import math
import os
import random
import threading
import time
from pathlib import Path

import httpx
import pytest
from support import SECRET_KEY
from support.api import users_with_tokens
from support.server import start_server, stop_server

from backend.artifacts import ArtifactStore
from backend.migrate import upgrade
from backend.tables import Role

pytestmark = pytest.mark.slow
RUNS = int(os.environ.get("REQUEST3D_RELIABILITY_RUNS", "1"))
"""How many times each kill test repeats (1 in the suite; docs/reliability.md)."""
CONTRACTORS = 4
CLIPS = 60


def _seed(url: str, data_dir: Path) -> tuple[list[str], str]:
    made = users_with_tokens(
        url,
        [
            *((f"c{i}", Role.contractor, ["write"]) for i in range(CONTRACTORS)),
            ("rita", Role.researcher, ["read"]),
        ],
        store=ArtifactStore(data_dir / "artifacts"),
        noise_clips=CLIPS,
    )
    tokens = [made[f"c{i}"][1] for i in range(CONTRACTORS)]
    reader = made["rita"][1]
    return tokens, reader


def _contractor(
    url: str, token: str, n: int, acked: dict, pending: dict, stop: threading.Event
) -> None:
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=10) as c:
        for i in range(n):
            if stop.is_set():
                return
            key = f"{token[-8:]}-{i}"
            try:
                lease = c.get("/api/v1/sketch-queue/next")
                if lease.status_code != 200:
                    return
                clip_id = lease.json()["clip_id"]
                values = [round(math.sin(i + t / 7), 4) for t in range(50)]
                pending[key] = (token, clip_id, values)
                r = c.post(
                    f"/api/v1/clips/{clip_id}/sketches",
                    json={"values": values},
                    headers={"Idempotency-Key": key},
                )
                if r.status_code in (200, 201):
                    acked[key] = r.json()["id"]
                    pending.pop(key, None)
            except httpx.HTTPError:
                return  # the server is gone: the key stays in the outbox


@pytest.mark.parametrize("run", range(RUNS))
def test_kill_9_during_concurrent_sketch_submissions(
    tmp_path: Path, database_url: str, run: int
) -> None:
    data_dir = tmp_path / "data"
    upgrade(database_url)
    tokens, reader = _seed(database_url, data_dir)
    env = {"REQUEST3D_SECRET_KEY": SECRET_KEY}
    server = start_server(data_dir, database_url=database_url, extra_env=env, args=("--no-worker",))
    acked: dict[str, int] = {}
    pending: dict[str, tuple] = {}
    stop = threading.Event()
    threads = [
        threading.Thread(
            target=_contractor,
            args=(server.url, t, CLIPS // CONTRACTORS, acked, pending, stop),
        )
        for t in tokens
    ]
    try:
        for t in threads:
            t.start()
        time.sleep(random.Random(run).uniform(0.5, 2.0))
        server.process.kill()  # SIGKILL mid-stream
        server.process.wait(timeout=30)
        stop.set()
        for t in threads:
            t.join(timeout=30)
    finally:
        stop_server(server, kill=True)
    again = start_server(data_dir, database_url=database_url, extra_env=env, args=("--no-worker",))
    try:
        with httpx.Client(base_url=again.url, timeout=30) as c:
            retried = 0
            for key, (token, clip_id, values) in list(pending.items()):
                r = c.post(
                    f"/api/v1/clips/{clip_id}/sketches",
                    json={"values": values},
                    headers={"Idempotency-Key": key, "Authorization": f"Bearer {token}"},
                )
                assert r.status_code in (200, 201, 409), r.text
                if r.status_code in (200, 201):
                    retried += 1
                    acked[key] = r.json()["id"]
            stored = c.get(
                "/api/v1/sketches",
                params={"limit": 500},
                headers={"Authorization": f"Bearer {reader}"},
            ).json()
    finally:
        stop_server(again)
    ids = [s["id"] for s in stored["items"]]
    lost = sorted(set(acked.values()) - set(ids))
    duplicated = len(ids) - len(set((s["clip_id"], s["contractor_id"]) for s in stored["items"]))
    print(
        f"RELIABILITY kill-sketches run={run} acknowledged={len(acked)} retried={retried} "
        f"stored={stored['total']} lost={len(lost)} duplicated={duplicated}"
    )
    assert not lost and duplicated == 0
    assert stored["total"] == len(acked)
