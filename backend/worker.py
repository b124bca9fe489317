"""The job worker process (``request3d worker``)."""

from __future__ import annotations

import logging
import signal
import threading

from backend.core.config import Settings

log = logging.getLogger("request3d.worker")


def run_worker(settings: Settings, *, once: bool = False) -> None:
    """Run until SIGTERM/SIGINT. The claiming loop lands with the backend's job queue."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    log.info("worker started (database %s)", settings.resolved_database_url.split("@")[-1])
    while not stop.is_set() and not once:
        stop.wait(1.0)
    log.info("worker stopped")
