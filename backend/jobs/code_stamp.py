"""Has this service's Python code on disk changed since a process started?

A worker imports the job kinds once, at start, but runs each job in a fresh subprocess that
imports the code on disk at that moment, and then promotes the job's outputs with its own,
older, classes. After an upgrade (or an edit) under a running worker the two disagree: a job
launched with a setting the old code does not know trains to the end and then fails to
register (seen in a real run, docs/results.md). So the worker stamps the code when it starts
and, when the stamp no longer matches, hands its job back unspent and restarts itself
(``backend.worker.CodeChanged``).

The stamp is the paths, sizes and modification times of the ``.py`` files of the
``backend``, ``models`` and ``sim`` packages and of the extra job kind modules
(``extra_job_kinds``): about 120 ``stat`` calls, 2 ms.
"""

from __future__ import annotations

import hashlib
import importlib
import sys
from collections.abc import Iterable
from pathlib import Path

PACKAGES = ("backend", "models", "sim")


def package_roots(extra_modules: Iterable[str] = ()) -> list[Path]:
    """The folders of the service's own packages, and the files (or package folders) of
    ``extra_modules`` (imported ones only)."""
    roots = [Path(importlib.import_module(name).__file__).parent for name in PACKAGES]
    for name in extra_modules:
        module = sys.modules.get(name)
        path = Path(module.__file__) if module is not None and module.__file__ else None
        if path is not None:
            roots.append(path.parent if path.name == "__init__.py" else path)
    return roots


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
