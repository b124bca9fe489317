"""A real ``request3d serve`` process on a free port, for tests and benchmarks."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

from support import SECRET_KEY

REPO_ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    """A TCP port nobody listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class LiveServer:
    """A real `request3d serve` process on a free port."""

    url: str
    data_dir: Path
    process: subprocess.Popen[str]
    log_path: Path

    @property
    def port(self) -> int:
        """The port it listens on."""
        return int(self.url.rsplit(":", 1)[1])

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


def start_server(
    data_dir: Path,
    *,
    database_url: str | None = None,
    extra_env: dict[str, str] | None = None,
    args: tuple[str, ...] = (),
    port: int | None = None,
    append_log: bool = False,
    timeout: float = 60.0,
) -> LiveServer:
    """Start `request3d serve` through the CLI and wait until /healthz answers.

    ``port`` defaults to a free one; a restart passes the old one. The server's output goes
    to ``data_dir/server.log`` (after what is there with ``append_log``, else replacing it).
    """
    port = free_port() if port is None else port
    env = os.environ.copy()
    env.update(
        {
            "REQUEST3D_DATA_DIR": str(data_dir),
            "REQUEST3D_LOG_LEVEL": "warning",
            "PYTHONUNBUFFERED": "1",
        }
    )
    if database_url:
        env["REQUEST3D_DATABASE_URL"] = database_url
        if not database_url.startswith("sqlite"):
            env.setdefault("REQUEST3D_SECRET_KEY", SECRET_KEY)
    env.update(extra_env or {})
    data_dir.mkdir(parents=True, exist_ok=True)
    log_path = data_dir / "server.log"
    with log_path.open("a" if append_log else "w") as log_file:
        process = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "serve", "--port", str(port), *args],
            env=env,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=data_dir,
        )
    server = LiveServer(f"http://127.0.0.1:{port}", data_dir, process, log_path)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"server exited with {process.returncode}:\n{server.log()}")
        try:
            if httpx.get(f"{server.url}/healthz", timeout=1.0).status_code == 200:
                return server
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    stop_server(server)
    raise RuntimeError(f"server did not answer on port {port} in {timeout}s:\n{server.log()}")


def stop_server(server: LiveServer, *, kill: bool = False) -> None:
    """Stop a server started by `start_server` (SIGKILL with kill=True)."""
    if server.process.poll() is None:
        if kill:
            server.process.kill()
        else:
            server.process.terminate()
        try:
            server.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.process.kill()
            server.process.wait()
