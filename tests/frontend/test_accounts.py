"""Accounts in a real browser: the first admin's one-time link, password, users; researchers'
tokens (create, use, revoke) and what they are refused."""

from __future__ import annotations

import re

import httpx
import pytest
from support.browser import Site, assert_fits_width, assert_no_console_errors, screenshot
from support.page_hooks import S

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


def test_first_admin_signs_in_once_sets_a_password_and_adds_a_contractor(site: Site, pages) -> None:
    link = re.search(r"(http://\S+/login\?once=\S+)", site.server.log()).group(1)
    page = pages.new()
    page.goto(link)
    page.click(S["login_submit"])
    page.wait_for_url(f"{site.url}/")
    assert page.get_attribute("body", "data-role") == "admin"
    assert page.is_visible("[data-no-password]")
    screenshot(page, "home-admin-first-run")
    page.click("[data-no-password] a")
    page.fill("[data-new-password]", "a new admin password")
    page.click("[data-password-save]")
    page.wait_for_selector("[data-password-done]:not([hidden])")
    # The link worked once; the password works from now on.
    page.click(S["logout"])
    page.wait_for_url("**/login")
    page.fill(S["login_user"], "admin")
    page.fill(S["login_password"], "a new admin password")
    page.click(S["login_submit"])
    page.wait_for_url(f"{site.url}/")
    assert page.locator("[data-no-password]").count() == 0
    page.goto("/admin/users")
    assert page.get_attribute(S["body"], "data-page") == "admin-users"
    page.fill("[data-user-name]", "newbie")
    page.select_option("[data-user-role]", "contractor")
    page.click("[data-user-create]")
    page.wait_for_selector("[data-user-row=newbie]")
    assert page.is_visible("[data-user-secret-box]")  # the generated password, once
    page.click("[data-user-link=newbie]")
    page.wait_for_function(
        "document.querySelector('[data-user-secret]').textContent.includes('once=')"
    )
    handover = page.inner_text("[data-user-secret]").strip()
    assert_fits_width(page)
    assert_no_console_errors(page)
    screenshot(page, "admin-users")
    # The new contractor opens the link in their own browser.
    theirs = pages.new()
    theirs.goto(handover)
    theirs.click(S["login_submit"])
    theirs.wait_for_url(f"{site.url}/")
    assert theirs.get_attribute("body", "data-role") == "contractor"
    assert theirs.is_visible(S["task_record"])
