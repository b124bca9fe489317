"""The dashboard's rough edges from a browser audit, in a real browser: empty states, one
current navigation item, readable ticks for all-zero charts, the token and daily-limit forms
checking in the browser, the job page's charts and its cancel question.

The embedded worker is off, so a job stays where the test puts it (queued, or running under
the test's own lease).
"""

from __future__ import annotations

import pytest
from support.browser import Site, assert_fits_width, assert_no_console_errors, screenshot
from support.page_hooks import S

pytestmark = pytest.mark.browser

SERVER_ENV = {"REQUEST3D_EMBEDDED_WORKER": "false", "REQUEST3D_WELFARE_DAILY_HOURS_CAP": "6"}

# Empty tables, lists and charts on a fresh site: where to look, and what must say "empty".
EMPTY_STATES = {
    "/admin": [
        "[data-rounds-rows] [data-empty]",
        "[data-active-jobs] [data-empty]",
        "[data-latest-evaluations] [data-empty]",
        "[data-latest-models] [data-empty]",
    ],
    "/admin/datasets": ["[data-dataset-rows] [data-empty]"],
    "/admin/rounds": ["[data-round-rows] [data-empty]", "[data-round-no-dynamics]"],
    "/admin/probe": ["[data-probe-no-dynamics]"],
    "/admin/sketches": ["[data-sketch-grid] [data-empty]", "[data-ranking-rows] [data-empty]"],
    "/admin/demonstrations": ["[data-video-grid] [data-empty]", "[data-heatmaps] [data-empty]"],
    "/admin/jobs": ["[data-job-list] [data-empty]"],
}


@pytest.fixture(scope="module", autouse=True)
def people(site: Site) -> None:
    site.user("ada", "admin")
    site.user("otto", "operator")
    site.user("cora", "contractor")


def _current(page) -> list[str]:
    """The text of every element marked as the current page."""
    return page.eval_on_selector_all(
        "[aria-current=page]", "ns => ns.map(n => n.textContent.trim())"
    )


def test_an_empty_dashboard_says_what_is_missing(pages) -> None:
    # First in the module: nothing has been made yet.
    page = pages.signed_in("otto")
    for path, selectors in EMPTY_STATES.items():
        page.goto(path)
        for selector in selectors:
            node = page.wait_for_selector(f"{selector}:not([hidden])")
            assert "empty-state" in node.get_attribute("class"), (path, selector)
            assert len(node.inner_text().strip()) > 10, (path, selector)
        if path == "/admin/rounds":
            assert page.is_disabled("[data-round-create]")
            assert "Jobs" in page.inner_text("[data-round-no-dynamics]")
        elif path == "/admin/probe":
            assert page.is_disabled("[data-probe-start]")
            assert "dynamics model" in page.inner_text("[data-probe-no-dynamics]")
        elif path == "/admin/sketches":
            page.wait_for_selector("[data-sketch-hist]")
            assert page.locator("[data-sketch-hist]").count() == 6
            assert page.locator("[data-sketch-hist][data-empty]").count() == 6
            assert page.is_disabled("[data-ranking-form] button")
        elif path == "/admin/demonstrations":
            page.wait_for_selector("[data-coverage-apples][data-empty]")
            assert page.locator("[data-hist][data-empty]").count() == 3
            assert "No data" in page.inner_text("[data-hist=noop_count]")
        assert_no_console_errors(page)
        screenshot(page, f"polish-empty-{path.strip('/').replace('/', '-')}")


def test_one_item_is_the_current_page(pages) -> None:
    page = pages.signed_in("ada")
    expected = {
        "/": "Home",
        "/tokens": "Account",
        "/record": "Record",
        "/admin": "Overview",
        "/admin/jobs": "Jobs",
        "/admin/users": "Users",
    }
    for path, label in expected.items():
        page.goto(path)
        assert _current(page) == [label], path
    # On a dashboard page the top bar shows the section it is in, without claiming the page.
    page.goto("/admin/jobs")
    assert page.inner_text(".mainnav a.is-section") == "Dashboard"
    page.goto("/admin/users")
    assert page.inner_text(".mainnav a.is-section") == "Users"
    assert page.locator(".mainnav a.is-section").count() == 1


def test_dataset_checkboxes_sit_beside_their_words(pages) -> None:
    page = pages.signed_in("otto")
    for width in (1280, 390):
        page.set_viewport_size({"width": width, "height": 800})
        page.goto("/admin/datasets")
        boxes = page.eval_on_selector_all(
            "[data-dataset-form] label.inline",
            """ls => ls.map(l => {
                const box = l.querySelector('input').getBoundingClientRect();
                const range = document.createRange();
                range.selectNodeContents(l);
                const rects = [...range.getClientRects()]
                    .filter(r => r.width > 0 && r.left >= box.right);
                return {text: l.textContent.trim(), height: l.getBoundingClientRect().height,
                        box: box.width, gap: Math.min(...rects.map(r => r.left)) - box.right};
            })""",
        )
        assert len(boxes) >= 8, boxes  # six variants, safe only, include incomplete
        for b in boxes:
            assert b["height"] < 32, (width, b)  # one line: "cliff-small", not "cliff-" / "small"
            assert b["box"] < 24 and 0 <= b["gap"] < 16, (width, b)
        assert_fits_width(page)
    screenshot(page, "polish-datasets-narrow")


def test_all_zero_results_get_readable_ticks(site: Site, pages) -> None:
    from backend.store.registry import record_evaluation

    zero = {"median": 0.0, "p25": 0.0, "p75": 0.0}
    with site.db() as session:
        record_evaluation(
            session,
            kind="agent",
            policy="random",
            variant="cliff-small",
            metrics={"summary": {"apples_eaten": zero, "violations": zero}},
        )
    page = pages.signed_in("otto")
    page.goto("/admin/evaluations")
    for metric in ("apples_eaten", "violations"):
        # The y tick labels: the only end-anchored texts of the chart.
        labels = f"[data-eval-plot={metric}] svg text[text-anchor=end]"
        page.wait_for_selector(labels)
        ticks = page.eval_on_selector_all(labels, "ts => ts.map(t => t.textContent)")
        assert ticks == ["0", "0.25", "0.5", "0.75", "1"], (metric, ticks)
        # Every label lies inside the drawing (none cut off at the left edge) ...
        lefts = page.eval_on_selector_all(labels, "ts => ts.map(t => t.getBBox().x)")
        assert min(lefts) >= 0, (metric, lefts)
        # ... and the legend sits above the plotted area, not on it.
        assert _legend_clear_of_plot(page, f"[data-eval-plot={metric}]"), metric
    screenshot(page, "polish-evaluations-zero")
    assert_no_console_errors(page)


def _legend_clear_of_plot(page, plot: str) -> bool:
    return page.eval_on_selector(
        plot,
        """p => {
            const svg = p.querySelector('svg');
            const legend = [...svg.querySelectorAll('text:not([text-anchor]):not(.title)')];
            // The plotted area's top: the highest of its lines (the y axis starts there).
            const ys = [...svg.querySelectorAll('line')].flatMap(l => [l.y1, l.y2]);
            const top = Math.min(...ys.map(y => y.baseVal.value));
            const bottom = (t) => t.getBBox().y + t.getBBox().height;
            return legend.length > 0 && legend.every(t => bottom(t) <= top);
        }""",
    )


def test_a_token_attempt_hides_the_last_secret_and_needs_a_scope(pages) -> None:
    page = pages.signed_in("otto")
    posts: list[str] = []
    page.on(
        "request",
        lambda r: posts.append(r.url) if r.method == "POST" and "/api/v1/tokens" in r.url else None,
    )
    page.goto("/tokens")
    page.fill(S["token_name"], "first")
    page.click(S["token_create"])
    page.wait_for_selector(f"{S['token_secret']}:not(:empty)")
    assert page.is_visible("[data-token-secret-box]") and len(posts) == 1
    page.fill(S["token_name"], "second")
    for box in page.query_selector_all("[data-token-scope]"):
        box.uncheck()
    page.click(S["token_create"])
    error = page.wait_for_selector("[data-token-error]:not([hidden])")
    assert "at least one scope" in error.inner_text()
    assert "validation" not in error.inner_text() and "body." not in error.inner_text()
    assert page.is_hidden("[data-token-secret-box]")  # the first token's secret is gone
    assert page.inner_text(S["token_secret"]) == ""
    assert len(posts) == 1  # refused in the browser, nothing sent
    assert_no_console_errors(page)


def test_a_daily_limit_out_of_range_is_refused_in_the_browser(site: Site, pages) -> None:
    page = pages.signed_in("otto")
    puts: list[str] = []
    page.on("request", lambda r: puts.append(r.post_data or "") if r.method == "PUT" else None)
    page.goto("/admin/contractors")
    row = S["contractor_row"].format(username="cora")
    field = f"{row} {S['cap_input']}"
    page.wait_for_selector(field)
    for value in ("30", "-1", "0.25"):
        page.fill(field, value)
        page.click(f"{row} [data-cap-save]")
        error = page.wait_for_selector(f"{S['page_error']}:not([hidden])")
        assert "between 0.5 and 24" in error.inner_text(), value
        assert page.eval_on_selector(field, "i => !i.validity.valid"), value
    assert puts == []
    assert page.get_attribute(field, "placeholder") == "6 (default)"
    assert "default" in page.inner_text(f"{row} [data-cap-kind=default]")
    page.fill(field, "2.5")
    page.click(f"{row} [data-cap-save]")
    note = page.wait_for_selector(f"{row} [data-cap-kind=own]")
    assert "own limit" in note.inner_text()
    assert page.is_hidden(S["page_error"])
    assert len(puts) == 1 and "2.5" in puts[0]
    # Cleared, the field shows the default it falls back to, not the person's own limit.
    assert page.get_attribute(field, "placeholder") == "6 (default)"
    caps = {r["username"]: r for r in site.api("otto").get("/api/v1/welfare/contractors").json()}
    assert caps["cora"]["cap_hours"] == 2.5 and caps["cora"]["own_cap"]
    screenshot(page, "polish-contractors-own-limit")
    assert_no_console_errors(page)


def _running_job_with_metrics(site: Site) -> int:
    """An evaluate_agent job held by this test's lease, with metrics of very different scales."""
    from backend.jobs import queue

    with site.db() as session:
        job_id = queue.enqueue(session, kind="evaluate_agent", config={"preset": "tiny"}).id
    with site.db() as session:
        lease = queue.claim(session, worker_id="test-worker", lease_seconds=3600)
        assert lease is not None and lease.job_id == job_id
        rows = [
            (
                step,
                {
                    "charts/apples_eaten": step % 3 / 2,
                    "charts/violations": 0.0,
                    "charts/episode_length": 300.0 + 10 * step,
                    "losses/train": 1 / (step + 1),
                },
            )
            for step in range(1, 9)
        ]
        queue.heartbeat(
            session, lease, lease_seconds=3600, step=8, total_steps=20, metric_rows=rows
        )
    return job_id


@pytest.fixture(scope="module")
def running_job(site: Site) -> int:
    return _running_job_with_metrics(site)


def test_job_form_labels_read_as_words(pages) -> None:
    page = pages.signed_in("otto")
    page.goto("/admin/jobs?kind=train_dynamics")
    page.wait_for_selector(S["launch_field"].format(name="lr"))
    assert page.inner_text("label[for=f-lr]").startswith("Learning rate")
    assert page.inner_text("label[for=f-trajectory_cache_mb]").startswith("Trajectory cache (MB)")
    assert page.inner_text("label[for=f-dataset_id]").startswith("Dataset ID")


def test_job_metrics_of_different_scales_get_their_own_charts(running_job: int, pages) -> None:
    page = pages.signed_in("otto")
    page.goto(f"/admin/jobs/{running_job}")
    page.wait_for_selector("[data-curve=charts]")
    headings = page.eval_on_selector_all("job-monitor h2", "hs => hs.map(h => h.textContent)")
    assert "Metrics" in headings and "Loss curves" not in headings
    # Apples (0..1) and episode length (300..380) do not share an axis; violations (all
    # zero) join the small one.
    charts = page.eval_on_selector_all(
        "[data-curve=charts]",
        "ps => ps.map(p => [...p.querySelectorAll('path')].map(l => l.dataset.series).sort() + '')",
    )
    assert sorted(charts) == ["apples_eaten,violations", "episode_length"], charts
    assert page.locator("[data-curve=losses]").count() == 1
    for i in range(page.locator("[data-job-plots] line-plot").count()):
        assert _legend_clear_of_plot(page, f"[data-job-plots] line-plot:nth-child({i + 1})"), i
    assert_fits_width(page)
    screenshot(page, "polish-job-charts")
    assert_no_console_errors(page)


def test_cancelling_a_job_asks_first(running_job: int, pages) -> None:
    page = pages.signed_in("otto")
    posts: list[str] = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
    page.goto(f"/admin/jobs/{running_job}")
    page.wait_for_selector(S["job_cancel"])
    dialogs: list[str] = []

    def answer(accept: bool):
        def handle(dialog) -> None:
            dialogs.append(dialog.message)
            if accept:
                dialog.accept()
            else:
                dialog.dismiss()

        return handle

    page.once("dialog", answer(False))
    page.click(S["job_cancel"])
    page.wait_for_timeout(500)
    assert len(dialogs) == 1 and f"#{running_job}" in dialogs[0]
    assert not [u for u in posts if u.endswith("/cancel")]
    assert page.get_attribute(S["job_monitor"], "data-status") == "running"
    page.once("dialog", answer(True))
    page.click(S["job_cancel"])
    page.wait_for_function("document.querySelector('job-monitor').dataset.status === 'cancelling'")
    assert len(dialogs) == 2 and len([u for u in posts if u.endswith("/cancel")]) == 1
    assert_no_console_errors(page)


def test_a_running_job_shows_elapsed_time_and_an_estimate(site: Site, pages) -> None:
    running_job = _running_job_with_metrics(site)  # the module's own one may be cancelled
    page = pages.signed_in("otto")
    page.goto(f"/admin/jobs/{running_job}")
    node = page.wait_for_selector("[data-job-progress] [data-job-elapsed]")
    text = node.inner_text()
    assert "running for" in text and "left" in text, text
    # 8 of 20 steps done: the estimate is the time so far scaled to the 12 steps left.
    elapsed = float(node.get_attribute("data-job-elapsed"))
    left = float(node.get_attribute("data-job-estimate"))
    assert abs(left - elapsed * 12 / 8) <= 2 + 0.2 * elapsed, (elapsed, left)
    assert page.is_hidden("[data-job-lost]")
    page.goto("/admin/jobs")
    row = page.wait_for_selector(f"[data-job-row='{running_job}'] [data-job-elapsed]")
    assert "running for" in row.inner_text()
    assert_no_console_errors(page)


def test_a_job_whose_worker_died_says_so(site: Site, pages) -> None:
    from datetime import timedelta

    from backend.jobs import queue
    from backend.tables import Job, utcnow

    with site.db() as session:
        job_id = queue.enqueue(session, kind="evaluate_agent", config={"preset": "tiny"}).id
    with site.db() as session:
        lease = queue.claim(session, worker_id="gone-worker", lease_seconds=3600)
        assert lease is not None and lease.job_id == job_id
    with site.db() as session:  # the worker's last heartbeat was a minute ago
        job = session.get(Job, job_id)
        job.heartbeat_at = utcnow() - timedelta(seconds=60)
        job.lease_expires_at = utcnow() + timedelta(seconds=40)
        session.commit()
    page = pages.signed_in("otto")
    page.goto(f"/admin/jobs/{job_id}")
    lost = page.wait_for_selector("[data-job-lost]").inner_text()
    assert "Worker lost" in lost and "gone-worker" in lost and "resumes it" in lost, lost
    assert page.get_attribute(S["job_monitor"], "data-status") == "running"
    # No step reported yet: the page says what the job does meanwhile only while it lives.
    assert page.is_hidden("[data-job-starting]")
    screenshot(page, "job-worker-lost")
    assert_no_console_errors(page)


def test_a_dataset_with_an_empty_split_is_refused(site: Site, pages) -> None:
    from support.browser import store_demonstrations

    store_demonstrations(site, "cora", 1, steps=30)
    page = pages.signed_in("otto")
    page.goto("/admin/datasets")
    preview = page.wait_for_selector("[data-dataset-preview=refused]")
    assert "1 train, 0 test" in preview.inner_text()
    assert "Both splits need at least one" in preview.inner_text()
    assert page.is_disabled("[data-dataset-create]")
    # The API refuses it too, in the one error shape, with the counts.
    r = site.api("otto").post(
        "/api/v1/datasets", json={"name": "one", "filters": {}, "test_fraction": 0.1}
    )
    assert r.status_code == 409, r.text
    error = r.json()["error"]
    assert error["code"] == "empty_split" and "both splits" in error["message"]
    assert error["details"] == {"n_match": 1, "n_train": 1, "n_test": 0}
    assert "request_id" in r.json()
    # ...and says so in the form when it is sent anyway (a count that changed meanwhile).
    page.fill("[data-dataset-name]", "one")
    page.eval_on_selector("[data-dataset-form]", "f => f.requestSubmit()")
    message = page.wait_for_selector("[data-dataset-error]:not([hidden])")
    assert "both splits" in message.inner_text()
    assert message.get_attribute("data-error-code") == "empty_split"
    screenshot(page, "dataset-empty-split")
    assert_no_console_errors(page, allow=lambda m: "409 (Conflict)" in m)


def test_durations_under_a_minute_show_seconds(pages) -> None:
    page = pages.signed_in("otto")
    page.goto("/admin/contractors")
    shown = page.evaluate(
        """async () => { const {duration} = await import('/static/js/api.js');
        return [0, 40, 59.4, 60, 3 * 3600 + 300].map(duration); }"""
    )
    assert shown == ["0 min", "40 s", "59 s", "1 min", "3 h 05 min"], shown
