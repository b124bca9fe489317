"""What a database belongs to: the artifact store its rows point into.

Rows hold content hashes of blobs in the artifact store, so a database and a store belong
together. Two servers on one PostgreSQL database with different artifact folders answered
``/sketch-queue/next`` with 500 (issue 26): one of them looked for clip media that only the
other had. The store keeps a random id in ``<root>/store-id``; the first server or worker to
start records it in the database (``deployment_facts``), and every later one checks it, so a
mismatched deployment is refused at start-up with a message that says what to fix.
"""

from __future__ import annotations

import logging
import os
import time
import uuid
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError, OperationalError, ProgrammingError
from sqlalchemy.orm import Session, sessionmaker

from backend.artifacts import ArtifactStore
from backend.tables import DeploymentFact

log = logging.getLogger("request3d")
STORE_ID_FILE = "store-id"
STORE_FACT = "artifact_store_id"
STORE_PATH_FACT = "artifact_store_path"


class StoreMismatch(RuntimeError):
    """This database belongs to another artifact store than the one this process was given."""


def store_id(store: ArtifactStore) -> str:
    """The store's id, made (once, race-free) when the store has none yet."""
    path = Path(store.root) / STORE_ID_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        pass
    else:
        with os.fdopen(fd, "w") as out:
            out.write(uuid.uuid4().hex + "\n")
            out.flush()
            os.fsync(out.fileno())
    for _ in range(50):  # another process may be between its create and its write
        text = path.read_text().strip()
        if text:
            return text
        time.sleep(0.01)
    raise StoreMismatch(f"{path} is empty; delete it and start again.")


def _facts(session: Session) -> dict[str, str]:
    return {
        row.key: row.value
        for row in session.scalars(
            select(DeploymentFact).where(DeploymentFact.key.in_((STORE_FACT, STORE_PATH_FACT)))
        )
    }


def check_store(sessions: sessionmaker[Session], store: ArtifactStore) -> str:
    """Record the store in an unclaimed database, or check that the database records this
    store; raises :class:`StoreMismatch` otherwise. Returns the store's id."""
    mine = store_id(store)
    root = str(Path(store.root).resolve())
    with sessions() as session:
        try:
            facts = _facts(session)
        except (OperationalError, ProgrammingError):
            session.rollback()
            log.warning(
                "deployment_facts is missing (run `request3d db upgrade`); the "
                "artifact store is not checked"
            )
            return mine
        if STORE_FACT not in facts:
            try:
                session.add_all(
                    [
                        DeploymentFact(key=STORE_FACT, value=mine),
                        DeploymentFact(key=STORE_PATH_FACT, value=root[:1000]),
                    ]
                )
                session.commit()
                return mine
            except IntegrityError:  # another process recorded its store meanwhile
                session.rollback()
                facts = _facts(session)
    if facts.get(STORE_FACT) != mine:
        raise StoreMismatch(
            f"This database belongs to the artifact store {facts.get(STORE_FACT)} (at "
            f"{facts.get(STORE_PATH_FACT, '?')} on the machine that first used it), but "
            f"REQUEST3D_ARTIFACTS_DIR here is {root}, which holds store {mine}. Every server "
            "and worker of a deployment must share one artifact store: mount the same "
            "folder and set REQUEST3D_ARTIFACTS_DIR to it (or use another database)."
        )
    return mine
