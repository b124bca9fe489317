"""Group commit for sketch submissions: many acknowledged writes per fsync.

SQLite has one writer and no group commit of its own: each commit is one fsync of the WAL
(``synchronous=FULL``), so sketches one transaction each top out at 1/fsync-time (about
100/s on a busy disk). Here requests hand their submission to one writer thread, which
checks and writes everything queued so far in one transaction (a rejected sketch writes
nothing, so the others stand; savepoints only when the database itself refuses a
statement), commits once, and only then answers each request with its sketch or its error.
Nothing is acknowledged before its commit, so durability is unchanged; only fsyncs are
shared. PostgreSQL groups concurrent commits by itself, but the same path serves both.

The request side is a coroutine (:meth:`SketchGroupCommit.submit`): the event loop hands
the submission over and awaits the answer, so a submission costs no worker thread of the
server's pool. The checks (idempotency key, lease) run in the writer's transaction, so they
and the write see the same state.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from dataclasses import dataclass

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from backend.core.errors import ApiError
from backend.store.sketches import prepare_sketch, write_sketch
from backend.tables import Sketch

log = logging.getLogger("request3d.group_commit")
MAX_BATCH = 64


@dataclass(frozen=True)
class SketchSubmission:
    """One sketch as submitted (see :func:`backend.store.sketches.prepare_sketch`)."""

    contractor_id: int
    clip_id: int
    values: list[float]
    time_spent_s: float | None
    idempotency_key: str


@dataclass
class _Item:
    submission: SketchSubmission
    request_id: str | None
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future[tuple[Sketch, bool]]
    result: tuple[Sketch, bool] | None = None
    error: BaseException | None = None
    retries: int = 0


class SketchGroupCommit:
    """One writer thread that checks and commits queued sketches together (started on
    first use)."""

    def __init__(self, factory: sessionmaker[Session], *, max_batch: int = MAX_BATCH) -> None:
        self._factory = factory
        self._max_batch = max_batch
        self._cv = threading.Condition()
        self._queue: list[_Item] = []
        self._thread: threading.Thread | None = None
        self._closed = False

    async def submit(
        self, submission: SketchSubmission, *, request_id: str | None = None
    ) -> tuple[Sketch, bool]:
        """Store one sketch; returns it and True once committed, or (a retry with the same
        idempotency key) the stored one and False; raises what checking or writing it
        raised (an ``ApiError`` for a rejected sketch)."""
        loop = asyncio.get_running_loop()
        item = _Item(submission, request_id, loop, loop.create_future())
        self._enqueue([item])
        return await item.future

    def close(self) -> None:
        """Stop the writer thread after the queue drains."""
        with self._cv:
            self._closed = True
            self._cv.notify()
            thread = self._thread
        if thread is not None:
            thread.join(timeout=30)

    def _enqueue(self, items: list[_Item], *, front: bool = False) -> None:
        with self._cv:
            if self._closed and not front:
                raise RuntimeError("the sketch writer is shut down")
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name="sketch-group-commit", daemon=True
                )
                self._thread.start()
            if front:  # retries go first, before what arrived since
                self._queue[:0] = items
            else:
                self._queue.extend(items)
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closed:
                    self._cv.wait()
                if not self._queue:
                    return
                batch = self._queue[: self._max_batch]
                del self._queue[: self._max_batch]
            retry = self._commit(batch)
            if retry:
                self._enqueue(retry, front=True)

    def _commit(self, batch: list[_Item]) -> list[_Item]:
        """Check and write a batch in one transaction; answer every item not to be retried.

        Optimistic first: no savepoints, since a rejected sketch (an ``ApiError`` from the
        checks) has written nothing. Only if the database itself refuses a statement (a
        unique-key race with another process) is the batch done again with a savepoint per
        sketch, so that the others still commit. Returns the items that lost such a race:
        checked again in the next transaction, they find the sketch stored by the winner.
        """
        retry: list[_Item] = []
        try:
            try:
                self._write(batch, retry, savepoints=False)
            except Exception as exc:  # noqa: BLE001  # the database refused a statement
                if len(batch) == 1:
                    self._failed(batch[0], exc, retry)
                else:
                    for item in batch:
                        item.result = item.error = None
                    self._write(batch, retry, savepoints=True)
        except Exception as exc:  # noqa: BLE001  # the commit failed: nothing was stored
            log.exception("group commit of %d sketches failed", len(batch))
            retry = []
            for item in batch:
                item.result = None
                item.error = item.error or exc
        again = {id(item) for item in retry}
        for item in batch:
            if id(item) not in again:
                _answer_soon(item)
        return retry

    def _write(self, batch: list[_Item], retry: list[_Item], *, savepoints: bool) -> None:
        with self._factory() as session:
            kept = False
            for item in batch:
                if not savepoints:
                    kept = self._store(session, item) or kept  # a database error propagates
                    continue
                savepoint = session.begin_nested()
                try:
                    stored = self._store(session, item)
                except Exception as exc:  # noqa: BLE001  # this sketch only
                    savepoint.rollback()
                    self._failed(item, exc, retry)
                    continue
                savepoint.commit()
                kept = stored or kept
            if kept:
                session.commit()
            else:
                session.rollback()

    @staticmethod
    def _store(session: Session, item: _Item) -> bool:
        """Check and write one sketch in the open transaction.

        True if it was written (or found: a retry); False if the checks rejected it, which
        writes nothing (``item.error`` says why). Anything else propagates.
        """
        session.info["request_id"] = item.request_id
        sub = item.submission
        try:
            found = prepare_sketch(
                session,
                contractor_id=sub.contractor_id,
                clip_id=sub.clip_id,
                values=sub.values,
                time_spent_s=sub.time_spent_s,
                idempotency_key=sub.idempotency_key,
            )
            if isinstance(found, Sketch):
                item.result = (found, False)
            else:
                item.result = (write_sketch(session, plan=found), True)
            return True
        except ApiError as exc:  # raised before this sketch wrote anything
            item.error = exc
            return False

    @staticmethod
    def _failed(item: _Item, exc: Exception, retry: list[_Item]) -> None:
        """A statement of this sketch failed in the database (its writes were undone)."""
        item.result = None
        if isinstance(exc, IntegrityError) and item.retries == 0:
            # Another process committed a sketch with this key first: look again, once.
            item.retries += 1
            retry.append(item)
        else:
            if not isinstance(exc, IntegrityError):
                log.error("storing a sketch failed", exc_info=exc)
            item.error = exc


def _answer_soon(item: _Item) -> None:
    try:
        item.loop.call_soon_threadsafe(_answer, item.future, item.result, item.error)
    except RuntimeError:  # the event loop is closed: the server is gone, nobody waits
        pass


def _answer(
    future: asyncio.Future[tuple[Sketch, bool]],
    result: tuple[Sketch, bool] | None,
    error: BaseException | None,
) -> None:
    if future.cancelled():  # the client went away; the sketch is stored all the same
        return
    if error is not None:
        future.set_exception(error)
    else:
        assert result is not None
        future.set_result(result)
