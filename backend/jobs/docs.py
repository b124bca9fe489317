"""Write ``docs/jobs/<kind>.md`` from the kinds themselves: ``python -m backend.jobs.docs``.

Each page is the kind's module docstring, a table of its config fields with the resolved value
under every preset, and its ``outputs``. ``tests/backend/jobs/test_docs.py`` fails when a page
differs from what this writes, so the pages cannot drift from the code.
"""

from __future__ import annotations

import inspect
import json
import sys
from pathlib import Path
from typing import Any

from backend.jobs.kinds import BUILTIN_KIND_MODULES, JobKind, get_kind, load_kinds

DOCS = Path(__file__).resolve().parents[2] / "docs" / "jobs"


def _type(annotation: Any) -> str:
    text = str(annotation).replace("typing.", "")
    if text.startswith("<class '"):
        text = text[len("<class '") : -2]
    return text.replace("NoneType", "None")


def _value(value: Any) -> str:
    if value is None:
        return "—"
    return _cell("`" + json.dumps(value) + "`")


def _cell(text: str) -> str:
    return text.replace("|", "\\|")  # a bare | would split the table cell


def _markdown(text: str) -> str:
    return text.replace("``", "`")  # docstrings are reST; the pages are Markdown


def render(kind: JobKind) -> str:
    """The Markdown page of one kind."""
    module = sys.modules[type(kind).__module__]
    doc = _markdown(inspect.cleandoc(module.__doc__ or ""))
    title, _, body = doc.partition("\n")
    title = title.removeprefix(f"`{kind.name}`: ")
    title = title[:1].upper() + title[1:]
    presets = list(kind.presets)
    resolved = {
        p: kind.resolve({"preset": p}, complete=False).model_dump(mode="json") for p in presets
    }
    lines = [
        f"# Job kind `{kind.name}`",
        "",
        title.strip(),
        "",
        body.strip(),
        "",
        f'Launch: `POST /api/v1/jobs` with `{{"kind": "{kind.name}", "config": {{...}}}}`. '
        "The config names a `preset` (default "
        f"`{kind.default_preset}`) and overrides any field below; unknown fields are refused "
        "with 422. The job stores the resolved config (every field filled in). "
        + (
            "On a worker with 2 or more GPUs this kind runs under torchrun, one process per GPU."
            if kind.distributed
            else "It runs as one process."
        ),
        "",
        "## Config",
        "",
        "| field | type | meaning | " + " | ".join(f"`{p}`" for p in presets) + " |",
        "|---|---|---|" + "---|" * len(presets),
    ]
    for name, field in kind.Config.model_fields.items():
        cells = [_value(resolved[p].get(name)) for p in presets]
        lines.append(
            f"| `{name}` | {_cell('`' + _type(field.annotation) + '`')} | "
            f"{_cell(field.description or '')} | " + " | ".join(cells) + " |"
        )
    lines += [
        "",
        "— means unset: required at launch, or chosen at run time as the meaning says.",
        "",
        "## Outputs",
        "",
        inspect.cleandoc(kind.outputs),
        "",
    ]
    return "\n".join(lines)


def builtin_kinds() -> list[JobKind]:
    """The built-in kinds, in registry order."""
    load_kinds()
    return [get_kind(m.rsplit(".", 1)[1]) for m in BUILTIN_KIND_MODULES]


def main() -> int:
    """Write every built-in kind's page."""
    DOCS.mkdir(parents=True, exist_ok=True)
    for kind in builtin_kinds():
        (DOCS / f"{kind.name}.md").write_text(render(kind))
        print(f"wrote docs/jobs/{kind.name}.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
