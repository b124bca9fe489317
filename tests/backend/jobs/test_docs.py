"""Every built-in job kind has its page in docs/jobs, and the page matches the code."""

from __future__ import annotations

from backend.jobs.docs import DOCS, builtin_kinds, render


def test_every_job_kind_page_is_current() -> None:
    stale = []
    for kind in builtin_kinds():
        page = DOCS / f"{kind.name}.md"
        if not page.exists() or page.read_text() != render(kind):
            stale.append(kind.name)
    assert stale == [], f"regenerate with `python -m backend.jobs.docs`: {stale}"


def test_every_config_field_is_described() -> None:
    for kind in builtin_kinds():
        missing = [n for n, f in kind.Config.model_fields.items() if not f.description]
        assert missing == [], f"{kind.name}: fields without a description: {missing}"


def test_evaluate_agent_variants_are_the_sims() -> None:
    from typing import get_args

    import sim
    from backend.jobs.kinds.evaluate_agent import Variant

    assert get_args(Variant) == tuple(sim.VARIANTS)
