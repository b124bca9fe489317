"""Nothing acknowledged is lost: a real server killed with SIGKILL right after answering."""

from __future__ import annotations

import math
from pathlib import Path

import httpx
from support.api import TEST_SECRET, users_with_tokens
from support.server import start_server, stop_server

from backend.artifacts import ArtifactStore
from backend.migrate import upgrade
from backend.tables import Role

CLIPS = 12


def _seed(database_url: str, data_dir: Path) -> tuple[str, str]:
    """A contractor and a researcher with tokens, and CLIPS clips; returns both tokens."""
    made = users_with_tokens(
        database_url,
        [("ann", Role.contractor, ["write"]), ("rita", Role.researcher, ["read"])],
        store=ArtifactStore(data_dir / "artifacts"),
        noise_clips=CLIPS,
    )
    (_, ann_token), (_, rita_token) = made["ann"], made["rita"]
    return ann_token, rita_token


def test_acknowledged_sketches_survive_sigkill(tmp_path: Path, database_url: str) -> None:
    data_dir = tmp_path / "data"
    url = database_url
    upgrade(url)
    ann_token, rita_token = _seed(url, data_dir)
    env = {"REQUEST3D_SECRET_KEY": TEST_SECRET}
    server = start_server(data_dir, database_url=url, extra_env=env, args=("--no-worker",))
    acknowledged: dict[str, dict] = {}
    try:
        with httpx.Client(
            base_url=server.url, headers={"Authorization": f"Bearer {ann_token}"}
        ) as c:
            for i in range(CLIPS):
                lease = c.get("/api/v1/sketch-queue/next").json()
                values = [round(math.cos(i + t / 10), 5) for t in range(50)]
                response = c.post(
                    f"/api/v1/clips/{lease['clip_id']}/sketches",
                    json={"values": values, "time_spent_s": 1.0},
                    headers={"Idempotency-Key": f"outbox-{i}"},
                )
                assert response.status_code == 201, response.text
                acknowledged[f"outbox-{i}"] = response.json()
            # The moment the last acknowledgement arrived: no graceful shutdown, no flush.
            server.process.kill()
            server.process.wait(timeout=30)
    finally:
        stop_server(server, kill=True)

    again = start_server(data_dir, database_url=url, extra_env=env, args=("--no-worker",))
    try:
        with httpx.Client(base_url=again.url) as c:
            stored = c.get(
                "/api/v1/sketches",
                params={"limit": 500},
                headers={"Authorization": f"Bearer {rita_token}"},
            ).json()
            assert stored["total"] == CLIPS
            by_id = {s["id"]: s for s in stored["items"]}
            for sketch in acknowledged.values():
                assert by_id[sketch["id"]]["values"] == sketch["values"]
            # The client's outbox retries after the restart get the stored sketches back.
            for key, sketch in acknowledged.items():
                retry = c.post(
                    f"/api/v1/clips/{sketch['clip_id']}/sketches",
                    json={"values": sketch["values"], "time_spent_s": 1.0},
                    headers={"Idempotency-Key": key, "Authorization": f"Bearer {ann_token}"},
                )
                assert retry.status_code == 200 and retry.json()["id"] == sketch["id"]
            total = c.get(
                "/api/v1/sketches", headers={"Authorization": f"Bearer {rita_token}"}
            ).json()["total"]
            assert total == CLIPS
    finally:
        stop_server(again)
