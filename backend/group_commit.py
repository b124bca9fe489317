"""Group commit for sketch submissions: many acknowledged writes per fsync.

SQLite has one writer and no group commit of its own: each commit is one fsync of the WAL
(``synchronous=FULL``), so sketches one transaction each top out at 1/fsync-time (about
100/s on a busy disk). Here request threads hand their checked sketch (a
:class:`~backend.crud.SketchPlan`) to one writer thread, which writes everything queued so
far in one transaction, a savepoint per sketch so that one conflict does not undo the
others, commits once, and only then wakes each request with its sketch or its error.
Nothing is acknowledged before its commit, so durability is unchanged; only fsyncs are
shared. PostgreSQL groups concurrent commits by itself, but the same path serves both.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field

from sqlalchemy.orm import Session, sessionmaker

from backend import crud
from backend.tables import Sketch

log = logging.getLogger("request3d.group_commit")
MAX_BATCH = 64


@dataclass
class _Item:
    plan: crud.SketchPlan
    request_id: str | None
    done: threading.Event = field(default_factory=threading.Event)
    result: Sketch | None = None
    error: BaseException | None = None


class SketchGroupCommit:
    """One writer thread that commits queued sketches together (started on first use)."""

    def __init__(self, factory: sessionmaker[Session], *, max_batch: int = MAX_BATCH) -> None:
        self._factory = factory
        self._max_batch = max_batch
        self._cv = threading.Condition()
        self._queue: list[_Item] = []
        self._thread: threading.Thread | None = None
        self._closed = False

    def write(self, plan: crud.SketchPlan, *, request_id: str | None = None) -> Sketch:
        """Write one sketch; returns it once committed, or raises what writing it raised."""
        item = _Item(plan, request_id)
        with self._cv:
            if self._closed:
                raise RuntimeError("the sketch writer is shut down")
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name="sketch-group-commit", daemon=True
                )
                self._thread.start()
            self._queue.append(item)
            self._cv.notify()
        item.done.wait()
        if item.error is not None:
            raise item.error
        assert item.result is not None
        return item.result

    def close(self) -> None:
        """Stop the writer thread after the queue drains."""
        with self._cv:
            self._closed = True
            self._cv.notify()
            thread = self._thread
        if thread is not None:
            thread.join(timeout=30)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closed:
                    self._cv.wait()
                if not self._queue:
                    return
                batch = self._queue[: self._max_batch]
                del self._queue[: self._max_batch]
            self._commit(batch)

    def _commit(self, batch: list[_Item]) -> None:
        try:
            with self._factory() as session, session.begin():
                if len(batch) == 1:  # alone: its error rolls back the whole transaction
                    session.info["request_id"] = batch[0].request_id
                    batch[0].result = crud.write_sketch(session, plan=batch[0].plan)
                for item in batch if len(batch) > 1 else ():
                    session.info["request_id"] = item.request_id
                    savepoint = session.begin_nested()
                    try:
                        item.result = crud.write_sketch(session, plan=item.plan)
                        savepoint.commit()
                    except Exception as exc:  # noqa: BLE001  # handed to the waiting request
                        savepoint.rollback()
                        item.error = exc
        except Exception as exc:  # noqa: BLE001  # the commit failed: nothing was stored
            log.exception("group commit of %d sketches failed", len(batch))
            for item in batch:
                item.result = None
                item.error = item.error or exc
        finally:
            for item in batch:
                item.done.set()
