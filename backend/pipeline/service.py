"""The service a pipeline run talks to: an embedded one in a data folder, and its accounts."""

from __future__ import annotations

import functools
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

from backend.jobs.run import die_with_parent
from backend.pipeline.client import ServiceClient, ServiceError

ADMIN_NAME = "pipeline-admin"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class EmbeddedService:
    """``request3d serve`` on the embedded default (SQLite, a data folder) on a free port,
    plus ``workers - 1`` extra ``request3d worker`` processes beside the one it starts."""

    def __init__(self, data_dir: Path, *, workers: int = 1, port: int | None = None) -> None:
        self.data_dir = data_dir.resolve()
        self.workers = max(1, workers)
        self.port = port or _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.processes: list[subprocess.Popen[bytes]] = []

    # The service must not outlive a pipeline that was killed.
    _die_with_us = staticmethod(functools.partial(die_with_parent, signal.SIGTERM))

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.update(
            REQUEST3D_DATA_DIR=str(self.data_dir),
            REQUEST3D_DATABASE_URL=f"sqlite:///{self.data_dir / 'request3d.db'}",
            REQUEST3D_PORT=str(self.port),
            REQUEST3D_LOG_LEVEL=env.get("REQUEST3D_LOG_LEVEL", "warning"),
        )
        # Jobs run side by side, one per worker: share the cores instead of oversubscribing.
        env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // self.workers)))
        return env

    def admin_token(self) -> str:
        """An admin API token for the pipeline, made once directly in the database."""
        path = self.data_dir / "pipeline-admin-token"
        if path.exists():
            return path.read_text().strip()
        from sqlalchemy import select

        from backend.accounts import create_token, create_user, generate_password
        from backend.core.db import make_engine, make_sessionmaker, transaction
        from backend.migrate import upgrade
        from backend.tables import Role, User

        url = self._env()["REQUEST3D_DATABASE_URL"]
        self.data_dir.mkdir(parents=True, exist_ok=True)
        upgrade(url)
        engine = make_engine(url)
        try:
            with transaction(make_sessionmaker(engine)) as session:
                user = session.scalar(select(User).where(User.username == ADMIN_NAME))
                if user is None:
                    user = create_user(
                        session, username=ADMIN_NAME, role=Role.admin, password=generate_password()
                    )
                _, token = create_token(
                    session,
                    user=user,
                    scopes=["read", "write", "jobs", "teleop:lockstep"],
                    name="pipeline",
                    days=365,
                )
        finally:
            engine.dispose()
        tmp = path.with_suffix(".tmp")
        tmp.write_text(token)
        tmp.chmod(0o600)
        tmp.replace(path)
        return token

    def start(self, timeout: float = 120.0) -> None:
        """Start the server (and extra workers) and wait until /healthz answers."""
        self.admin_token()
        log = (self.data_dir / "service.log").open("ab")
        self.processes.append(
            subprocess.Popen(
                [sys.executable, "-m", "backend.cli", "serve", "--port", str(self.port)],
                env=self._env(),
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=self.data_dir,
                preexec_fn=self._die_with_us,
            )
        )
        for _ in range(self.workers - 1):
            self.processes.append(
                subprocess.Popen(
                    [sys.executable, "-m", "backend.cli", "worker"],
                    env=self._env(),
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    cwd=self.data_dir,
                    preexec_fn=self._die_with_us,
                )
            )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.processes[0].poll() is not None:
                raise ServiceError(f"the embedded service exited; see {self.data_dir}/service.log")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        self.stop()
        raise ServiceError(f"the embedded service did not start in {timeout:g} s")

    def stop(self) -> None:
        """Stop every process it started."""
        for process in reversed(self.processes):
            if process.poll() is None:
                process.terminate()
        for process in self.processes:
            try:
                process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                process.kill()
        self.processes.clear()

    def __enter__(self) -> EmbeddedService:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


@dataclass
class Account:
    """A pipeline account and its API token."""

    username: str
    role: str
    token: str


def provision(admin: ServiceClient, *, username: str, role: str, scopes: list[str]) -> Account:
    """Create (or reset) an account through the API and give it a token of its own."""
    from backend.accounts import generate_password

    password = generate_password()
    try:
        admin.post("/api/v1/users", {"username": username, "role": role, "password": password})
    except ServiceError as exc:
        if exc.status != 409:
            raise
        users = admin.list_all("/api/v1/users")
        user = next(u for u in users if u["username"] == username)
        admin.request("PATCH", f"/api/v1/users/{user['id']}", json={"password": password})
    # Tokens are made from a signed-in session (never from another token), as a person would.
    with httpx.Client(base_url=admin.base_url, timeout=60) as browser:
        login = browser.post(
            "/api/v1/auth/login", json={"username": username, "password": password}
        )
        if login.status_code != 200:
            raise ServiceError(f"login as {username} failed: {login.text[:300]}")
        csrf = login.json()["csrf_token"]
        made = browser.post(
            "/api/v1/tokens",
            json={"name": "pipeline", "scopes": scopes, "days": 30},
            headers={"X-CSRF-Token": csrf},
        )
        if made.status_code != 201:
            raise ServiceError(f"token for {username} failed: {made.text[:300]}")
        return Account(username=username, role=role, token=made.json()["secret"])
