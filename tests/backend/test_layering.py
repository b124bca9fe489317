"""The direction of imports in ``backend/`` (docs/architecture.md, "Direction of imports").

Read from the source with ``ast``, so every import counts: those inside functions and under
``if TYPE_CHECKING:`` as well as the module-level ones (a lazy import is still a dependency,
and one that hides a circle). Lower layers never import higher ones:

    backend.main, backend.cli                   entry points: nothing imports them
    backend.api.*, backend.pages, api_docs      the web layer: the only users of FastAPI
    everything else in backend/                 the domain: storage, jobs, teleop, pipeline
    backend.core.*, backend.tables              the foundation: settings, db, errors, schema

and no two backend modules import each other, directly or around a circle. In the web
process, only ``backend.inference`` imports PyTorch or a learned model.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

WEB = ("backend.api", "backend.pages", "backend.api_docs", "backend.main")
"""The modules that serve HTTP (and their packages)."""
ENTRY_POINTS = ("backend.main", "backend.cli")
"""Where the processes start (``uvicorn backend.main:...``, ``request3d``)."""
FOUNDATION = ("backend.core", "backend.tables")
"""What every layer may use; it uses nothing above itself."""
FASTAPI = ("fastapi", "starlette")
WORKER_SIDE = ("backend.jobs", "backend.worker", "backend.pipeline", "backend.cli")
"""What runs jobs (and the job kinds, which name their models' configs); the rest of backend/
is the web process and what it uses."""
INFERENCE = "backend.inference"
"""The one module of the web process that runs learned models."""
TORCH_FREE_MODELS = ("models.vocabulary",)
"""What the web process may read from ``models`` without loading PyTorch."""
FASTAPI_OUTSIDE_WEB = {"backend.core.errors"}
"""The one error shape (``ApiError`` is plain Python) also installs its handlers on the app."""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def _modules(package: str) -> dict[str, Path]:
    return {_module_name(p): p for p in sorted((ROOT / package).rglob("*.py"))}


def _imported(name: str, path: Path) -> Iterator[tuple[str, int]]:
    """Every module ``name`` imports (``from a import b`` yields ``a`` and ``a.b``), with
    the line."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the package, one level up per extra dot
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, *([node.module] if node.module else [])])
            else:
                module = node.module or ""
            yield module, node.lineno
            for alias in node.names:
                yield f"{module}.{alias.name}", node.lineno


def _within(module: str, prefixes: tuple[str, ...] | set[str]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


@cache
def _graph() -> dict[str, dict[str, int]]:
    """``{module: {backend module it imports: line}}`` over ``backend/``."""
    modules = _modules("backend")
    graph: dict[str, dict[str, int]] = {}
    for name, path in modules.items():
        edges: dict[str, int] = {}
        for target, line in _imported(name, path):
            if target in modules and target != name:
                edges.setdefault(target, line)
        graph[name] = edges
    return graph


def _where(module: str, line: int) -> str:
    return f"{_modules('backend')[module].relative_to(ROOT)}:{line}"


def test_the_foundation_imports_nothing_above_it() -> None:
    wrong = [
        f"{_where(m, line)} ({m} imports {t})"
        for m, edges in _graph().items()
        if _within(m, FOUNDATION)
        for t, line in edges.items()
        if not _within(t, FOUNDATION) and t != "backend"
    ]
    assert not wrong, (
        "backend.core and backend.tables may import only each other; pass what they need "
        "from above as an argument (as install_error_handlers takes error_page): "
        + "; ".join(wrong)
    )


def test_only_the_web_layer_imports_the_web_layer() -> None:
    wrong = [
        f"{_where(m, line)} ({m} imports {t})"
        for m, edges in _graph().items()
        if not _within(m, WEB)
        for t, line in edges.items()
        if _within(t, WEB)
    ]
    assert not wrong, (
        "domain modules must not depend on the API or the pages; move the HTTP part "
        "(a dependency, a route) into backend/api/: " + "; ".join(wrong)
    )


def test_fastapi_is_used_only_by_the_web_layer() -> None:
    wrong = sorted(
        {
            f"{_where(name, line)} ({name} imports {target.partition('.')[0]})"
            for name, path in _modules("backend").items()
            if not _within(name, WEB) and name not in FASTAPI_OUTSIDE_WEB
            for target, line in _imported(name, path)
            if _within(target, FASTAPI)
        }
    )
    assert not wrong, (
        "domain modules must not import FastAPI or Starlette; put request handling in "
        "backend/api/ and call the domain from there: " + "; ".join(wrong)
    )


def test_only_inference_runs_learned_models_in_the_web_process() -> None:
    wrong = sorted(
        f"{_where(name, line)} ({name} imports {target})"
        for name, path in _modules("backend").items()
        if not _within(name, WORKER_SIDE) and name != INFERENCE
        for target, line in _imported(name, path)
        if _within(target, ("torch",))
        or (_within(target, ("models",)) and not _within(target, TORCH_FREE_MODELS))
    )
    assert not wrong, (
        "the web process loads and runs learned models only through backend.inference (its "
        "slots bound what they cost); call it instead: " + "; ".join(wrong)
    )


def test_nothing_imports_an_entry_point() -> None:
    wrong = [
        f"{_where(m, line)} ({m} imports {t})"
        for m, edges in _graph().items()
        for t, line in edges.items()
        if t in ENTRY_POINTS
    ]
    assert not wrong, (
        "backend.main and backend.cli are where processes start; move what others need "
        "from them into a module both can import: " + "; ".join(wrong)
    )


def _cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycles_among_backend_modules() -> None:
    graph = _graph()
    cycles = _cycles(graph)
    described = [
        ", ".join(f"{m} -> {t} ({_where(m, graph[m][t])})" for m in c for t in graph[m] if t in c)
        for c in cycles
    ]
    assert not cycles, (
        "backend modules import each other in a circle; move what both need into the lower "
        "one (or a new module both import): " + " | ".join(described)
    )


def test_the_cycle_finder_finds_cycles() -> None:
    graph = {"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b": 1}, "b": {}}) == []


@pytest.mark.parametrize("package", ["sim", "models"])
def test_sim_and_models_never_import_the_backend(package: str) -> None:
    wrong = [
        f"{path.relative_to(ROOT)}:{line} imports {target}"
        for name, path in _modules(package).items()
        for target, line in _imported(name, path)
        if _within(target, ("backend",))
    ]
    assert not wrong, f"{package}/ is a library the backend uses, never the reverse: {wrong}"
