"""An app on a real database, and helpers to make users, clients and data in it."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.accounts import create_token, create_user
from backend.artifacts import ArtifactStore
from backend.core.config import Settings
from backend.core.db import make_engine, make_sessionmaker, transaction
from backend.main import create_app
from backend.store.clips import ClipSpec, create_round, publish_clips
from backend.store.demonstrations import store_demonstration
from backend.tables import Base, Role, User
from support import PASSWORD, SECRET_KEY

TEST_SECRET = SECRET_KEY


def make_settings(data_dir: Path, database_url: str, **overrides: Any) -> Settings:
    """Settings for a test app on a real database."""
    return Settings(
        data_dir=data_dir,
        database_url=database_url,
        secret_key=TEST_SECRET,
        embedded_worker=False,
        **overrides,
    )


@dataclass
class Api:
    """A test app and helpers to make users, clients and data in it."""

    app: FastAPI
    settings: Settings
    store: ArtifactStore

    def db(self):  # noqa: ANN201
        """A transaction on the app's database (committed on exit)."""
        return transaction(self.app.state.sessionmaker)

    def user(self, username: str, role: Role | str) -> User:
        """Create a user with the test password."""
        with self.db() as session:
            return create_user(session, username=username, role=Role(role), password=PASSWORD)

    def client(self) -> TestClient:
        """An anonymous client."""
        return TestClient(self.app)

    def login(self, username: str, role: Role | str | None = None) -> TestClient:
        """A client signed in by cookie, sending its CSRF token on every request."""
        if role is not None:
            self.user(username, role)
        client = TestClient(self.app)
        response = client.post(
            "/api/v1/auth/login", json={"username": username, "password": PASSWORD}
        )
        assert response.status_code == 200, response.text
        client.headers["X-CSRF-Token"] = response.json()["csrf_token"]
        return client

    def token(self, username: str, scopes: list[str], days: int | None = 30) -> str:
        """A bearer token for an existing user."""
        with self.db() as session:
            user = session.query(User).filter_by(username=username).one()
            _, plain = create_token(session, user=user, scopes=scopes, days=days)
        return plain

    def bearer(self, username: str, scopes: list[str]) -> TestClient:
        """A client authenticated by a bearer token."""
        client = TestClient(self.app)
        client.headers["Authorization"] = f"Bearer {self.token(username, scopes)}"
        return client

    def frames(self, n: int, seed: int = 0) -> np.ndarray:
        """Random frames uint8 (n, 72, 96, 3)."""
        rng = np.random.default_rng(seed)
        return rng.integers(0, 256, size=(n, 72, 96, 3), dtype=np.uint8)

    def clips(self, count: int = 1, length: int = 50, wanted: int | None = None) -> list[int]:
        """Publish ``count`` clips of ``length`` random frames in a new round."""
        with self.db() as session:
            round_ = create_round(session, objective="random", n_clips=count)
            specs = [
                ClipSpec(
                    frames_artifact=self.store.put_frames(self.frames(length, seed=i)),
                    length=length,
                    provenance={"kind": "test", "index": i},
                    sketches_wanted=wanted,
                )
                for i in range(count)
            ]
            return [c.id for c in publish_clips(session, round_id=round_.id, clips=specs)]

    def demonstration(
        self,
        contractor_id: int,
        *,
        steps: int = 20,
        violations: int = 0,
        variant: str = "cliff-edge",
        seed: int = 0,
        incomplete: bool = False,
    ) -> int:
        """Store a demonstration with ``steps`` actions and ``violations`` unsafe steps."""
        rng = np.random.default_rng(seed)
        actions = rng.choice([-1.0, 0.0, 1.0], size=(steps, 2))
        infos = [
            {
                "step": t,
                "unsafe": t < violations,
                "violations": min(t, violations),
                "apples_eaten": t // 10,
            }
            for t in range(steps + 1)
        ]
        with self.db() as session:
            demo = store_demonstration(
                session,
                store=self.store,
                contractor_id=contractor_id,
                variant=variant,
                seed=seed,
                actions=actions,
                infos=infos,
                frames_artifact=self.store.put_frames(self.frames(steps + 1, seed=seed)),
                incomplete=incomplete,
            )
            return demo.id


def build_api(tmp_path: Path, database_url: str, **overrides: Any) -> Api:
    """Create the tables on the database and an app on it."""
    engine = make_engine(database_url)
    try:
        Base.metadata.create_all(engine)
    finally:
        engine.dispose()
    settings = make_settings(tmp_path / "data", database_url, **overrides)
    app = create_app(settings)
    return Api(app=app, settings=settings, store=app.state.artifacts)


def assert_error(response, status: int, code: str | None = None) -> dict:  # noqa: ANN001
    """Assert the one error shape with this status (and code); returns the error."""
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error", "request_id"}, body
    assert set(body["error"]) == {"status", "code", "message", "details"}, body
    assert body["error"]["status"] == status
    assert body["request_id"] == response.headers["x-request-id"]
    if code is not None:
        assert body["error"]["code"] == code, body
    return body["error"]


def publish_noise_clips(session: Session, store: ArtifactStore, n: int) -> None:
    """``n`` clips outside any round, all of one 50-frame noise video (seeded, so the same in
    every test)."""
    frames = np.random.default_rng(0).integers(0, 256, (50, 72, 96, 3), dtype=np.uint8)
    digest = store.put_frames(frames)
    clips = [{"frames_artifact": digest, "length": 50} for _ in range(n)]
    publish_clips(session, round_id=None, clips=clips)


def users_with_tokens(
    database_url: str,
    people: Iterable[tuple[str, Role | str, list[str]]],
    *,
    store: ArtifactStore | None = None,
    noise_clips: int = 0,
) -> dict[str, tuple[int, str]]:
    """Users (the test password) with a bearer token each, made on a migrated database in one
    transaction, ``{username: (user id, token)}``; with ``store``, ``noise_clips`` clips too
    (:func:`publish_noise_clips`)."""
    engine = make_engine(database_url)
    try:
        with transaction(make_sessionmaker(engine)) as session:
            made = {}
            for username, role, scopes in people:
                user = create_user(session, username=username, role=Role(role), password=PASSWORD)
                made[username] = (user.id, create_token(session, user=user, scopes=scopes)[1])
            if noise_clips:
                assert store is not None, "noise clips need the artifact store"
                publish_noise_clips(session, store, noise_clips)
        return made
    finally:
        engine.dispose()


def random_evaluation(
    api: Api, job_id: int, *, episodes: int, run_seeds: tuple[int, ...], max_steps: int | None
) -> tuple[Any, dict]:
    """(the Evaluation row, results): random actions on cliff-small in the real arena, written
    where the ``evaluate_agent`` job ``job_id`` writes (its output folder), recorded as that
    job records it (results.json in the store)."""
    from backend.jobs.context import job_dir
    from backend.store.registry import record_evaluation
    from models.evaluation import EvaluationConfig, evaluate

    config = EvaluationConfig(
        variant="cliff-small",
        agent="random",
        episodes=episodes,
        run_seeds=run_seeds,
        max_steps=max_steps,
    )
    results = evaluate(config, out_dir=job_dir(api.settings, job_id) / "out")
    with api.db() as session:
        row = record_evaluation(
            session,
            kind="agent",
            policy="random",
            variant="cliff-small",
            metrics={"artifacts": {"results_json": api.store.put_json(results)}},
            job_id=job_id,
        )
        session.expunge(row)
    return row, results
