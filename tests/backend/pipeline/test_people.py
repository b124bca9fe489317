"""Simulated people against a real server: lockstep recording and the clip oracle."""

from __future__ import annotations

import io

import numpy as np
import pytest
from support.api import users_with_tokens
from support.server import start_server, stop_server

import sim
from backend.migrate import upgrade
from backend.pipeline.client import ServiceClient, ServiceError
from backend.pipeline.people import ClipOracle, record_demonstrations
from backend.tables import Role


def _token(database_url: str, username: str, role: Role, scopes: list[str]) -> str:
    return users_with_tokens(database_url, [(username, role, scopes)])[username][1]


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory):
    data = tmp_path_factory.mktemp("service")
    url = f"sqlite:///{data / 'request3d.db'}"
    upgrade(url)
    tokens = {
        "recorder": _token(url, "rec", Role.operator, ["teleop:lockstep"]),
        "reader": _token(url, "reader", Role.researcher, ["read"]),
        "contractor": _token(url, "ann", Role.contractor, ["write"]),
    }
    server = start_server(data, database_url=url)
    yield server, tokens
    stop_server(server)


def test_lockstep_recording_stores_exactly_the_explorers_episode(service) -> None:
    server, tokens = service
    episodes = record_demonstrations(
        server.url, tokens["recorder"], "cliff-small", 2, mistake_rate=0.0, explorer_seed=7
    )
    assert len(episodes) == 2 and len({e.seed for e in episodes}) == 2
    reader = ServiceClient(server.url, tokens["reader"])
    for episode in episodes:
        plan = sim.explorer.run_episode(
            "cliff-small",
            episode.seed,
            mistake_rate=0.0,
            controller_seed=episode.controller_seed,
            explorer_seed=7 + episodes.index(episode) + 1,
        )
        meta = reader.get(f"/api/v1/demonstrations/{episode.demonstration_id}")
        assert (meta["seed"], meta["length"], meta["incomplete"]) == (
            episode.seed,
            episode.steps,
            False,
        )
        assert meta["violations"] == 0  # mistake rate 0: the explorer never makes one
        raw = reader.download(f"/api/v1/demonstrations/{episode.demonstration_id}/trajectory.npz")
        with np.load(io.BytesIO(raw)) as z:
            np.testing.assert_array_equal(z["actions"], plan.actions)  # bit for bit
            replayed = sim.replay("cliff-small", episode.seed, z["actions"])
            np.testing.assert_array_equal(z["frames"], replayed.frames)


def test_recorders_side_by_side_never_stall(service) -> None:
    # Episode boundaries used to lose a lockstep acknowledgement (the next episode's first
    # frame reset it), which stalled a stream for 30 s; several recorders made it likely.
    import threading

    server, tokens = service
    results: dict[int, list] = {}
    errors: list[BaseException] = []

    def record(i: int) -> None:
        try:
            results[i] = record_demonstrations(
                server.url,
                tokens["recorder"],
                "cliff-small",
                3,
                mistake_rate=0.0,
                explorer_seed=100 * i,
            )
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=record, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert errors == []
    ids = [e.demonstration_id for r in results.values() for e in r]
    assert len(ids) == len(set(ids)) == 9


def test_clip_oracle_lines_clip_frames_up_with_the_real_arena(service) -> None:
    server, tokens = service
    [episode] = record_demonstrations(
        server.url, tokens["recorder"], "cliff-small", 1, mistake_rate=0.0, explorer_seed=3
    )
    reader = ServiceClient(server.url, tokens["reader"])
    raw = reader.download(f"/api/v1/demonstrations/{episode.demonstration_id}/trajectory.npz")
    with np.load(io.BytesIO(raw)) as z:
        actions = z["actions"]
    truth = sim.replay("cliff-small", episode.seed, actions, render_observations=False).infos
    prefix, length = 10, 50
    # A clip whose actions are the demonstration's own must get the demonstration's infos.
    clip = {
        "provenance": {
            "start_state": {"trajectory": str(episode.demonstration_id), "prefix_frames": prefix},
            "actions": actions[prefix - 1 : prefix - 1 + length].tolist(),
        }
    }
    infos = ClipOracle(reader).infos(clip)
    assert len(infos) == length
    assert [i["step"] for i in infos] == [i["step"] for i in truth[prefix : prefix + length]]
    assert [i["agent_xy"] for i in infos] == [
        i["agent_xy"] for i in truth[prefix : prefix + length]
    ]


def test_errors_come_back_in_words(service) -> None:
    server, tokens = service
    client = ServiceClient(server.url, tokens["contractor"])
    with pytest.raises(ServiceError, match="403") as caught:
        client.get("/api/v1/demonstrations")
    assert caught.value.code == "forbidden"
    with pytest.raises(ServiceError, match="no answer"):
        ServiceClient("http://127.0.0.1:9", "x").request("GET", "/healthz", retries=0)
