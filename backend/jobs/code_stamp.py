"""Has this service's Python code on disk changed since a process started?

A worker imports the job kinds once, at start, but runs each job in a fresh subprocess that
imports the code on disk at that moment, and then promotes the job's outputs with its own,
older, classes. After an upgrade (or an edit) under a running worker the two disagree: a job
launched with a setting the old code does not know trains to the end and then fails to
register (seen in a real run, docs/results.md). So the worker stamps the code when it starts
and, when the stamp no longer matches, hands its job back unspent and restarts itself
(``backend.worker.CodeChanged``).

The web process has the same skew (it validates job launches with the classes it loaded at
start) but cannot restart under its connected contractors, so it only says so:
``/healthz``'s ``code_current`` and a banner on the dashboard (:class:`CodeWatch`).

The stamp is the paths, sizes and modification times of the ``.py`` files of the
``backend``, ``models`` and ``sim`` packages and of the extra job kind modules
(``extra_job_kinds``): about 120 ``stat`` calls, 2 ms.
"""

from __future__ import annotations

import hashlib
import importlib.util
import sys
import time
from collections.abc import Iterable
from pathlib import Path

PACKAGES = ("backend", "models", "sim")


def package_roots(extra_modules: Iterable[str] = ()) -> list[Path]:
    """The folders of the service's own packages, and the files (or package folders) of
    ``extra_modules``, all found without importing them (ones that cannot be found are left
    out: their import fails where they are loaded)."""
    roots: list[Path] = []
    for name in (*PACKAGES, *extra_modules):
        module = sys.modules.get(name)
        origin = module.__file__ if module is not None else _origin(name)
        if origin:
            path = Path(origin)
            roots.append(path.parent if path.name == "__init__.py" else path)
    return roots


def _origin(name: str) -> str | None:
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    return spec.origin if spec is not None and spec.has_location else None


def code_stamp(roots: Iterable[Path] | None = None) -> str:
    """A short hash of the paths, sizes and modification times of the ``.py`` files in
    ``roots`` (folders, searched recursively, or files; default: :func:`package_roots`)."""
    h = hashlib.sha256()
    for root in roots if roots is not None else package_roots():
        root = Path(root)
        for path in [root] if root.is_file() else sorted(root.rglob("*.py")):
            try:
                st = path.stat()
            except FileNotFoundError:  # removed while we looked: the next stamp differs
                continue
            h.update(f"{path}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


class CodeWatch:
    """Whether the code under ``roots`` changed since this watch was made.

    :meth:`changed` stamps the code again at most every ``min_interval_s`` seconds (a public
    route may call it on every request) and stays true once it was.
    """

    def __init__(self, roots: Iterable[Path] | None = None, *, min_interval_s: float = 0.0) -> None:
        self.roots = list(roots) if roots is not None else package_roots()
        self.stamp = code_stamp(self.roots)
        self.min_interval_s = min_interval_s
        self._checked_at = time.monotonic()
        self._changed = False

    def changed(self) -> bool:
        """True when a ``.py`` file under the roots was added, removed or modified."""
        now = time.monotonic()
        if not self._changed and now - self._checked_at >= self.min_interval_s:
            self._checked_at = now
            self._changed = code_stamp(self.roots) != self.stamp
        return self._changed
