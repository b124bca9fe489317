"""Helpers the test folders share, imported by name (``tests/`` is on pytest's path).

- :mod:`support.server`: a real ``request3d serve`` on a free port (``start_server``).
- :mod:`support.api`: an app on a real database and signed-in test clients (``Api``).
- :mod:`support.browser`: the browser tests' live site, pages and assertions.
- :mod:`support.page_hooks`: every selector the browser tests use.

Fixtures stay in each folder's ``conftest.py``; plain helpers live here, so that no test
imports a ``conftest`` module (there is one per folder, and which of them ``import
conftest`` finds depends on which folders a run collects).
"""

PASSWORD = "correct horse battery staple"
"""The password of every account the tests and benchmarks make."""

SECRET_KEY = "test-81FTBjhMFtIa6biJoAcPgHgWXJE0DPQ3ctPw6sR3WbeCr0XT"
"""REQUEST3D_SECRET_KEY of every test server (random enough for the key check: issue 26)."""
