"""Browser tests: Debian's Chromium (headless, through Playwright) against a real server.

One server (``request3d serve`` on SQLite, embedded worker, a free port) and one browser per
test module; every test gets a fresh browser context at 1280x720. Data the pages need is made
through the real code paths (``support.browser``): users with ``backend.accounts``,
demonstrations and clips from real arena frames with ``backend.store``, models saved with
``models.checkpoint``.

Each page's console errors are collected (``page.console_errors``) and screenshots go to
``test-artifacts/frontend/`` (gitignored).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from playwright import sync_api  # a dev dependency: `./run test` installs it
from support.browser import CHROMIUM, CHROMIUM_ARGS, SERVER_ENV, Pages, Site
from support.server import start_server, stop_server

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def site(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Site]:
    """A real server for the whole test module (SQLite, embedded worker).

    A module may add settings with a ``SERVER_ENV`` dict of its own.
    """
    data_dir = tmp_path_factory.mktemp("site")
    env = {**SERVER_ENV, **getattr(request.module, "SERVER_ENV", {})}
    server = start_server(data_dir, extra_env=env)
    built = Site(server=server, env=env)
    try:
        yield built
    finally:
        stop_server(built.server)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian's Chromium, headless, for the whole test module."""
    # `./run test` installs Debian's Chromium; a missing browser is a broken setup, not a skip.
    assert Path(CHROMIUM).exists(), (
        f"no Chromium at {CHROMIUM}: run `./run test` (it installs Debian's chromium) or set "
        "REQUEST3D_CHROMIUM"
    )
    with sync_api.sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield chromium
        finally:
            chromium.close()


@pytest.fixture
def pages(browser: Any, site: Site) -> Iterator[Pages]:
    opened = Pages(browser, site)
    try:
        yield opened
    finally:
        opened.close()
