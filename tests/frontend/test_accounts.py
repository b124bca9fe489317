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
    assert page.locator("a[href='/api/v1/sketches/export.npz']").count() == 1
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


def test_a_role_changes_on_save_only_and_a_refusal_shows_in_its_row(site: Site, pages) -> None:
    site.user("ada", "admin")
    page = pages.signed_in("ada")
    patches: list[str] = []
    page.on(
        "request",
        lambda r: patches.append(r.post_data or "") if r.method == "PATCH" else None,
    )
    page.goto("/admin/users")
    page.wait_for_selector("[data-user-row=rita]")
    # Arrow keys on a focused select fire "change" at every press: nothing may be sent.
    page.focus("[data-user-role-of=rita]")
    page.keyboard.press("ArrowUp")
    page.wait_for_timeout(500)
    assert patches == []
    assert page.input_value("[data-user-role-of=rita]") != "researcher"
    roles = {u["username"]: u["role"] for u in site.api("ada").get("/api/v1/users").json()["items"]}
    assert roles["rita"] == "researcher"
    page.select_option("[data-user-role-of=rita]", "operator")
    page.click("[data-user-role-save=rita]")
    page.wait_for_function(
        "document.querySelector('[data-user-role-save=rita]')?.disabled === true"
    )
    roles = {u["username"]: u["role"] for u in site.api("ada").get("/api/v1/users").json()["items"]}
    assert roles["rita"] == "operator" and len(patches) == 1
    # Deactivating asks first; dismissing the question changes nothing.
    page.once("dialog", lambda d: d.dismiss())
    page.click("[data-user-active=admin]")
    page.wait_for_timeout(300)
    assert len(patches) == 1
    page.once("dialog", lambda d: d.accept())
    page.click("[data-user-active=admin]")
    page.wait_for_selector("[data-user-row=admin] >> text=deactivated")
    # Now ada is the last active admin: demoting herself is refused, in her row, and her row
    # goes on showing the role she still has.
    page.select_option("[data-user-role-of=ada]", "contractor")
    page.click("[data-user-role-save=ada]")
    error = page.wait_for_selector("[data-user-row-error=ada]:not([hidden])")
    assert "admin" in error.inner_text() and error.get_attribute("data-error-code")
    assert page.input_value("[data-user-role-of=ada]") == "admin"
    assert page.is_hidden("[data-user-error]")
    roles = {u["username"]: u["role"] for u in site.api("ada").get("/api/v1/users").json()["items"]}
    assert roles["ada"] == "admin"
    page.click("[data-user-active=admin]")  # activating asks nothing
    page.wait_for_selector("[data-user-row=admin] >> text=active")
    assert_no_console_errors(page, allow=lambda m: "409 (Conflict)" in m)  # the refusal


def test_an_empty_sketch_queue_is_not_time_on_task(site: Site, pages) -> None:
    site.user("cleo", "contractor")
    page = pages.signed_in("cleo")
    beats: list[str] = []
    page.on("request", lambda r: beats.append(r.url) if "welfare/heartbeat" in r.url else None)
    page.goto("/sketch")
    page.wait_for_selector("[data-sketch-empty]:not([hidden])")
    assert page.get_attribute("welfare-meter", "data-paused") is not None
    # An empty state instead of a widget that looks usable: no video, drawing area or
    # buttons; where to go meanwhile, and when to come back.
    assert page.is_hidden("[data-sketch-work]")
    for hook in ("sketch_area", "sketch_video", "sketch_undo", "sketch_submit"):
        assert page.is_hidden(S[hook]), hook
    empty = page.inner_text("[data-sketch-empty]")
    assert "Nothing to sketch right now" in empty and "every 10 seconds" in empty
    assert page.get_attribute("[data-sketch-empty-record]", "href") == "/record"
    screenshot(page, "sketch-empty-queue")
    # Heartbeats come every 2 s here while someone works; moving the mouse over a page with
    # nothing to sketch for 5 s sends none, and credits nothing.
    for i in range(10):
        page.mouse.move(300 + 20 * i, 300)
        page.wait_for_timeout(500)
    assert beats == []
    assert page.request.get("/api/v1/welfare/me").json()["seconds_today"] == 0
    assert_no_console_errors(page)


def test_api_reference_pages_render_without_internet(site: Site, pages) -> None:
    page = pages.new()
    elsewhere: list[tuple[str, str]] = []
    here = (site.url + "/", "blob:" + site.url + "/")  # ReDoc's web worker is a blob of its own
    page.on(
        "request",
        lambda r: None if r.url.startswith(here) else elsewhere.append((r.resource_type, r.url)),
    )
    page.goto("/docs")
    page.wait_for_selector("[data-path='/api/v1/clips/{clip_id}/sketches']")
    assert page.locator(".opblock").count() > 30
    page.goto("/redoc")
    page.wait_for_selector('text="/api/v1/sketch-queue/next"', timeout=30_000)
    # Scripts, styles and the schema came from the service itself, none from a CDN; ReDoc's
    # "API docs by Redocly" footer asks for its logo, an image that may stay missing.
    assert [u for kind, u in elsewhere if kind != "image"] == [], elsewhere
    assert all("redoc.ly" in u for _, u in elsewhere), elsewhere
    assert_no_console_errors(page, allow=lambda m: "ERR_NAME_NOT_RESOLVED" in m)


def test_the_hand_over_panel_shows_only_the_account_just_made(site: Site, pages) -> None:
    site.user("hana", "admin")
    page = pages.signed_in("hana")
    page.context.grant_permissions(["clipboard-read", "clipboard-write"])
    page.goto("/admin/users")
    box = "[data-user-secret-box]"
    # A generated password: shown once, for that account, with a copy button.
    page.fill("[data-user-name]", "gen.one")
    page.click("[data-user-create]")
    page.wait_for_selector("[data-user-row='gen.one']")
    assert page.get_attribute(box, "data-user-secret-for") == "gen.one"
    assert "gen.one" in page.inner_text("[data-user-secret-label]")
    secret = page.inner_text("[data-user-secret]").strip()
    assert len(secret) >= 10
    page.click("[data-user-secret-copy]")
    page.wait_for_selector("[data-user-secret-copied]:not([hidden])")
    assert page.evaluate("navigator.clipboard.readText()") == secret
    # A typed password: the panel confirms that account, and shows no password at all.
    page.fill("[data-user-name]", "typed-two")
    page.fill("[data-user-form] input[name=password]", "a typed password 42")
    page.click("[data-user-create]")
    page.wait_for_selector("[data-user-row='typed-two']")
    assert page.get_attribute(box, "data-user-secret-for") == "typed-two"
    assert "typed-two" in page.inner_text("[data-user-secret-label]")
    assert "password you typed" in page.inner_text(box)
    assert secret not in page.inner_text(box) and page.is_hidden("[data-user-secret]")
    assert page.is_hidden("[data-user-secret-copy]")
    # A refusal (the name is taken) clears the panel and says why.
    page.fill("[data-user-name]", "gen.one")
    page.click("[data-user-create]")
    page.wait_for_selector("[data-user-error]:not([hidden])")
    assert page.is_hidden(box)
    assert secret not in page.inner_text("body")
    # A name the pattern refuses is explained in words before anything is sent.
    page.fill("[data-user-name]", "ann smith@example")
    posts: list[str] = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
    page.click("[data-user-create]")
    message = page.eval_on_selector("[data-user-name]", "i => i.validationMessage")
    assert "letters, digits" in message and posts == []
    assert_no_console_errors(page, allow=lambda m: "409 (Conflict)" in m)
    # On a phone the table's actions are off to the right: the page says so.
    assert page.is_hidden("[data-scroll-hint]")
    page.set_viewport_size({"width": 390, "height": 844})
    assert page.is_visible("[data-scroll-hint]")
    screenshot(page, "admin-users-phone")


def test_sign_in_shows_that_it_is_busy(site: Site, pages) -> None:
    site.user("wendy", "researcher")
    page = pages.new()
    page.goto("/login")
    page.evaluate(
        """() => { const b = document.querySelector('[data-login-submit]');
        window.buttonLog = [];
        new MutationObserver(() => window.buttonLog.push(
          {disabled: b.disabled, busy: b.getAttribute('aria-busy'), text: b.textContent}))
          .observe(b, {attributes: true, childList: true, characterData: true, subtree: true}); }"""
    )
    page.fill(S["login_user"], "wendy")
    page.fill(S["login_password"], "not the password at all")
    page.click(S["login_submit"])
    page.wait_for_selector("[data-login-error]:not([hidden])")
    log = page.evaluate("window.buttonLog")
    assert {"disabled": True, "busy": "true", "text": "Signing in…"} in log, log
    # Back to normal for the next try.
    assert page.is_enabled(S["login_submit"])
    assert page.inner_text(S["login_submit"]) == "Sign in"
    assert page.get_attribute(S["login_submit"], "aria-busy") == "false"
    assert_no_console_errors(page, allow=lambda m: "401" in m)
