"""The browser tests' live site, pages and assertions (Playwright on Debian's Chromium).

The fixtures that build these (``site``, ``browser``, ``pages``) are in
``tests/frontend/conftest.py``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from support import PASSWORD
from support.page_hooks import S
from support.server import REPO_ROOT, LiveServer, start_server, stop_server

CHROMIUM = os.environ.get("REQUEST3D_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
VIEWPORT = {"width": 1280, "height": 720}
ARTIFACTS = REPO_ROOT / "test-artifacts" / "frontend"

# Quick heartbeats so progress shows up within a second or two in the tests.
SERVER_ENV = {
    "REQUEST3D_JOB_HEARTBEAT_SECONDS": "0.5",
    "REQUEST3D_JOB_POLL_SECONDS": "0.3",
    "REQUEST3D_TELEOP_PROCESSES": "1",
    "REQUEST3D_WELFARE_HEARTBEAT_SECONDS": "2",
}


@dataclass
class Site:
    """The live server of a test module and helpers to put data in it."""

    server: LiveServer
    env: dict[str, str]
    users: dict[str, int] = field(default_factory=dict)

    @property
    def url(self) -> str:
        return self.server.url

    @property
    def database_url(self) -> str:
        return f"sqlite:///{self.server.data_dir / 'request3d.db'}"

    def db(self):  # noqa: ANN201
        """A transaction on the server's database (committed on exit)."""
        from backend.core.db import make_engine, make_sessionmaker, transaction

        if not hasattr(self, "_sessions"):
            self._sessions = make_sessionmaker(make_engine(self.database_url))
        return transaction(self._sessions)

    @property
    def store(self):  # noqa: ANN201
        from backend.artifacts import ArtifactStore

        return ArtifactStore(self.server.data_dir / "artifacts")

    def user(self, username: str, role: str) -> int:
        """Create a user (the real account code path) with the test password."""
        from backend.accounts import create_user
        from backend.tables import Role

        with self.db() as session:
            user = create_user(session, username=username, role=Role(role), password=PASSWORD)
            self.users[username] = user.id
        return self.users[username]

    def api(self, username: str) -> httpx.Client:
        """An HTTP client signed in as ``username`` (CSRF header set)."""
        client = httpx.Client(base_url=self.url, timeout=30)
        r = client.post("/api/v1/auth/login", json={"username": username, "password": PASSWORD})
        r.raise_for_status()
        client.headers["X-CSRF-Token"] = r.json()["csrf_token"]
        return client

    def restart(self, *, down_for: float = 0.0) -> None:
        """Stop the server and start it again on the same port and data folder."""
        stop_server(self.server)
        time.sleep(down_for)
        self.start()

    def stop(self) -> None:
        stop_server(self.server)

    def start(self) -> None:
        """Start the server again on the same port and data folder."""
        self.server = start_server(
            self.server.data_dir, extra_env=self.env, port=self.server.port, append_log=True
        )


class Pages:
    """Opens pages in fresh contexts and closes them at the end of the test."""

    def __init__(self, browser: Any, site: Site) -> None:
        self.browser = browser
        self.site = site
        self.contexts: list[Any] = []

    def new(self) -> Any:
        """A page in a fresh context (no cookies, empty IndexedDB) with console collection."""
        context = self.browser.new_context(viewport=VIEWPORT, base_url=self.site.url)
        context.set_default_timeout(15_000)
        self.contexts.append(context)
        page = context.new_page()
        page.console_errors = []
        page.on(
            "console",
            lambda m: page.console_errors.append(m.text) if m.type == "error" else None,
        )
        page.on("pageerror", lambda e: page.console_errors.append(f"pageerror: {e}"))
        return page

    def signed_in(self, username: str) -> Any:
        """A page signed in through the login form."""
        page = self.new()
        login(page, username)
        return page

    def close(self) -> None:
        for context in self.contexts:
            context.close()


def login(page: Any, username: str, next_path: str = "/") -> None:
    """Sign in through the login form and wait for the start page."""
    page.goto(f"/login?next={next_path}")
    page.fill(S["login_user"], username)
    page.fill(S["login_password"], PASSWORD)
    page.click(S["login_submit"])
    page.wait_for_url(lambda url: "/login" not in url)


def screenshot(page: Any, name: str) -> Path:
    """Write a full-page screenshot to test-artifacts/frontend/<name>.png."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path


def assert_fits_width(page: Any) -> None:
    """No horizontal scrolling at the viewport width."""
    widths = page.evaluate(
        "() => [document.documentElement.scrollWidth, document.documentElement.clientWidth]"
    )
    assert widths[0] <= widths[1] + 1, f"horizontal scrolling: content {widths[0]} > {widths[1]}"


def assert_no_console_errors(page: Any, allow: Callable[[str], bool] = lambda _: False) -> None:
    errors = [e for e in page.console_errors if not allow(e)]
    assert errors == [], f"console errors on {page.url}: {errors}"


# -- data through the real code paths -------------------------------------------------------


def arena_frames(variant: str, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray, list]:
    """(frames (T+1, 72, 96, 3), actions (T, 2), infos (T+1)) of a real arena episode."""
    import sim
    from sim.random_actions import sample_actions

    if variant not in _ENVS:  # building an arena costs more than 50 steps in it
        _ENVS[variant] = sim.make(variant)
    env = _ENVS[variant]
    obs, info = env.reset(seed=seed)
    frames, infos = [obs], [info]
    actions = sample_actions(seed, steps, max_turn_actions=5, max_forward_actions=20)
    done = 0
    for t, action in enumerate(actions):
        obs, _, terminated, truncated, info = env.step(action)
        frames.append(obs)
        infos.append(info)
        done = t + 1
        if terminated or truncated:
            break
    return np.stack(frames), np.asarray(actions[:done], dtype=np.float32), infos


_ENVS: dict[str, Any] = {}


def store_demonstrations(site: Site, contractor: str, n: int, steps: int = 60) -> list[int]:
    """Record ``n`` short arena episodes as demonstrations (store_demonstration)."""
    from backend.store.demonstrations import store_demonstration

    ids = []
    for i in range(n):
        frames, actions, infos = arena_frames("cliff-small", steps, seed=100 + i)
        with site.db() as session:
            demo = store_demonstration(
                session,
                store=site.store,
                contractor_id=site.users[contractor],
                variant="cliff-small",
                seed=100 + i,
                actions=actions,
                infos=infos,
                frames_artifact=site.store.put_frames(frames),
            )
            ids.append(demo.id)
    return ids


def publish_clips(site: Site, n: int, length: int = 50, seed: int = 0) -> list[int]:
    """A random-objective round of ``n`` clips of real arena frames (backend.store.clips)."""
    from backend.store.clips import ClipSpec, create_round
    from backend.store.clips import publish_clips as store_clips

    with site.db() as session:
        round_ = create_round(session, objective="random", n_clips=n)
        specs = []
        for i in range(n):
            frames, _, _ = arena_frames("cliff-small", length - 1, seed=seed + i)
            specs.append(
                ClipSpec(
                    frames_artifact=site.store.put_frames(frames[:length]),
                    length=min(length, len(frames)),
                    provenance={"kind": "test", "index": i},
                )
            )
        return [c.id for c in store_clips(session, round_id=round_.id, clips=specs)]
