"""Researchers in a real browser: the token page (create, use, revoke), no dashboard."""

from __future__ import annotations

import httpx
import pytest
from conftest import Site, assert_fits_width, assert_no_console_errors, screenshot
from page_hooks import S

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module", autouse=True)
def people(site: Site) -> None:
    site.user("rita", "researcher")


def test_researcher_creates_uses_and_revokes_a_token(site: Site, pages) -> None:
    page = pages.signed_in("rita")
    assert page.is_visible("[data-task=tokens]") and page.is_visible("[data-task=api-docs]")
    page.goto("/tokens")
    assert page.get_attribute(S["body"], "data-page") == "tokens"
    assert page.locator("a[href='/docs']").count() >= 1
    assert page.locator("a[href='/api/v1/sketches/export.csv']").count() == 1
    page.fill(S["token_name"], "notebook")
    page.check("[data-token-scope=jobs]")
    page.click(S["token_create"])
    page.wait_for_selector(f"{S['token_secret']}:not(:empty)")
    secret = page.inner_text(S["token_secret"]).strip()
    page.wait_for_selector(f"{S['token_row']}[data-token-status=active]")
    assert_fits_width(page)
    screenshot(page, "tokens")
    bearer = {"Authorization": f"Bearer {secret}"}
    me = httpx.get(f"{site.url}/api/v1/me", headers=bearer)
    assert me.status_code == 200 and me.json()["user"]["username"] == "rita"
    assert sorted(me.json()["scopes"]) == ["jobs", "read"]
    page.on("dialog", lambda dialog: dialog.accept())
    page.click(S["token_revoke"])
    page.wait_for_selector(f"{S['token_row']}[data-token-status=revoked]")
    assert httpx.get(f"{site.url}/api/v1/me", headers=bearer).status_code == 401
    assert_no_console_errors(page)


def test_researcher_is_refused_the_dashboard_and_recording(pages) -> None:
    page = pages.signed_in("rita")
    for path in ("/admin/jobs", "/record/cliff-small", "/sketch"):
        response = page.goto(path)
        assert response.status == 403, path
        assert page.get_attribute(S["error"], "data-error-code") == "forbidden"
