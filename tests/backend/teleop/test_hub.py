"""backend.teleop.hub: where the web process starts its arena processes."""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import pytest

from backend.core.config import Settings
from backend.teleop.hub import TeleopHub

pytestmark = pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux's"
)


def _hub(tmp_path: Path, **settings: object) -> TeleopHub:
    return TeleopHub(Settings(data_dir=tmp_path, teleop_processes=3, **settings))


def test_pinned_arena_processes_take_the_servers_cores_in_turn(tmp_path: Path) -> None:
    cores = sorted(os.sched_getaffinity(0))

    async def start_three() -> list[set[int]]:
        hub = _hub(tmp_path, teleop_pin_cores=True)
        try:
            for _ in range(3):
                process = await hub._choose()
                process.channels[len(hub.processes)] = object()  # busy: the next one is new
            assert [p.core for p in hub.processes] == [cores[i % len(cores)] for i in range(3)]
            return [os.sched_getaffinity(p.process.pid) for p in hub.processes]
        finally:
            for p in hub.processes:
                p.close()
                p.reap()

    pinned = asyncio.run(start_three())
    assert pinned == [{cores[i % len(cores)]} for i in range(3)]


def test_unpinned_arena_processes_may_run_on_any_core(tmp_path: Path) -> None:
    async def start_one() -> set[int]:
        hub = _hub(tmp_path)
        process = await hub._choose()
        try:
            assert process.core is None
            return os.sched_getaffinity(process.process.pid)
        finally:
            process.close()
            process.reap()

    assert asyncio.run(start_one()) == os.sched_getaffinity(0)
