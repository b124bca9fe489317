"""Fixtures for the pipeline tests.

Each test folder's ``conftest.py`` is the module ``conftest`` while that folder's tests are
collected, so this one re-exports the root helpers (``start_server``, ``stop_server``) for
``from conftest import ...`` here, as ``tests/backend/conftest.py`` does.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

_spec = importlib.util.spec_from_file_location(
    "_tests_root_conftest_pipeline", Path(__file__).resolve().parents[1] / "conftest.py"
)
_root = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = _root  # dataclasses look their module up while being defined
_spec.loader.exec_module(_root)
start_server = _root.start_server
stop_server = _root.stop_server
