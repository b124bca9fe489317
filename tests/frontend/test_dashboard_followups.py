"""Issue 25's rest, in a real browser: a reward ensemble's progress across its members,
synthesis before its first step, the job form's order and pickers, the demonstrations
filter by username, the plots' legends, ticks and bars, and the sketch export's layout.

The embedded worker is off, so a job stays where the test puts it (running under the test's
own lease).
"""

from __future__ import annotations

import pytest
from support.browser import Site, assert_no_console_errors, screenshot
from support.page_hooks import S

pytestmark = pytest.mark.browser

SERVER_ENV = {"REQUEST3D_EMBEDDED_WORKER": "false"}


@pytest.fixture(scope="module", autouse=True)
def people(site: Site) -> None:
    site.user("otto", "operator")
    site.user("cora", "contractor")


LEASES: dict[int, object] = {}  # job id -> this module's lease on it


def _running(site: Site, kind: str, config: dict, **beat) -> int:
    """A job of ``kind`` held by this test's lease, with one heartbeat of ``beat``."""
    from backend.jobs import queue

    with site.db() as session:
        job_id = queue.enqueue(session, kind=kind, config=config).id
    with site.db() as session:
        # Jobs an earlier test launched are queued too (no worker runs here): hold them as well.
        for _ in range(10):
            lease = queue.claim(session, worker_id="test-worker", lease_seconds=3600)
            if lease is None or lease.job_id == job_id:
                break
        assert lease is not None and lease.job_id == job_id
        LEASES[job_id] = lease
        if beat:
            queue.heartbeat(session, lease, lease_seconds=3600, **beat)
    return job_id


def test_a_reward_ensemble_reports_progress_across_its_members(site: Site, pages) -> None:
    from backend.jobs.kinds.train_reward import across_members

    # What the members' reporters send (models.training.Reporter): member 0 done, member 1
    # at step 400 of 1000; each counts its steps from 0.
    sent: list[dict] = []
    forward = across_members(sent.append)
    for member, last in ((0, 1000), (1, 400)):
        for step in range(200, last + 1, 200):
            forward(
                {
                    "step": step,
                    "total_steps": 1000,
                    "member": member,
                    "num_members": 3,
                    "metrics": {"losses/train": 1 / step},
                }
            )
    assert [e["step"] for e in sent] == [200, 400, 600, 800, 1000, 1200, 1400]
    assert {e["total_steps"] for e in sent} == {3000}
    job_id = _running(
        site,
        "train_reward",
        {"preset": "tiny", "num_seeds": 3, "total_steps": 1000},
        step=sent[-1]["step"],
        total_steps=sent[-1]["total_steps"],
        metrics=sent[-1]["metrics"],
        metric_rows=[(e["step"], e["metrics"]) for e in sent],
    )
    page = pages.signed_in("otto")
    page.goto(f"/admin/jobs/{job_id}")
    step = page.wait_for_selector("[data-job-step]")
    assert "member 2 of 3, step 400 of 1000" in step.inner_text(), step.inner_text()
    assert page.get_attribute(S["job_monitor"] + " [data-progress]", "data-progress") == str(
        1400 / 3000
    )
    # Every member's points are on the curve, not only the last member's.
    curve = page.wait_for_selector("[data-curve=losses]")
    assert curve.get_attribute("data-points") == "7"
    page.goto("/admin/jobs")
    row = page.wait_for_selector(f"[data-job-row='{job_id}'] [data-job-step-text]")
    assert row.inner_text() == "member 2 of 3, step 400 of 1000"
    screenshot(page, "job-reward-members")
    assert_no_console_errors(page)


def test_synthesis_says_what_it_does_before_its_first_step(site: Site, pages) -> None:
    from backend.jobs.kinds.synthesize_queries import SynthesizeQueriesConfig, total_steps

    # The total the job announces before it starts is the one models.synthesis counts to.
    config = SynthesizeQueriesConfig(num_queries=10, batch_size=4, objective="max_reward")
    assert total_steps(config) == 3 * (config.optimiser_steps + 1)
    assert total_steps(SynthesizeQueriesConfig(num_queries=10, batch_size=4)) == 3
    silent = _running(site, "synthesize_queries", {"preset": "tiny", "dynamics_model_id": 1})
    announced = _running(
        site,
        "synthesize_queries",
        {"preset": "tiny", "dynamics_model_id": 1},
        step=0,
        total_steps=12,
        metric_rows=[(0, {})],
    )
    page = pages.signed_in("otto")
    page.goto("/admin/rounds")
    cell = page.wait_for_selector(f"[data-synthesis-row='{silent}'] [data-synthesis-progress]")
    assert "0 / 0" not in cell.inner_text() and "starting" in cell.inner_text()
    cell = page.wait_for_selector(f"[data-synthesis-row='{announced}'] [data-synthesis-progress]")
    assert "0 / 12" in cell.inner_text()
    page.goto(f"/admin/jobs/{announced}")
    assert "step 0 of 12" in page.wait_for_selector("[data-job-step]").inner_text()
    assert page.is_visible("[data-job-starting]")
    assert_no_console_errors(page)


def test_the_job_form_runs_in_pipeline_order_with_pickers(site: Site, pages) -> None:
    from backend.tables import Dataset

    with site.db() as session:  # a row is enough for the picker (no demonstrations needed)
        dataset = Dataset(name="picked", test_fraction=0.1, split_seed=0, n_train=0, n_test=0)
        session.add(dataset)
        session.commit()
        dataset_id = dataset.id
    page = pages.signed_in("otto")
    page.goto("/admin/jobs")
    page.wait_for_selector(S["launch_field"].format(name="dataset_id"))
    kinds = page.eval_on_selector_all(S["launch_kind"] + " option", "os => os.map(o => o.value)")
    assert kinds[:7] == [
        "train_dynamics",
        "evaluate_dynamics",
        "synthesize_queries",
        "train_reward",
        "train_sparse_reward",
        "evaluate_agent",
        "pipeline_report",
    ], kinds
    assert page.input_value(S["launch_kind"]) == "train_dynamics"
    # Ids are chosen from what exists, as on the query-rounds form.
    picker = S["launch_field"].format(name="dataset_id")
    assert page.eval_on_selector(picker, "n => n.tagName") == "SELECT"
    options = page.eval_on_selector_all(picker + " option", "os => os.map(o => o.textContent)")
    assert f"#{dataset_id} picked" in options, options
    page.select_option(picker, str(dataset_id))
    sent: list[dict] = []
    page.on(
        "request",
        lambda r: sent.append(r.post_data_json) if r.url.endswith("/api/v1/jobs") else None,
    )
    page.click(S["launch_submit"])
    page.wait_for_url("**/admin/jobs/*")
    assert sent and sent[0]["config"]["dataset_id"] == dataset_id, sent
    page.goto("/admin/jobs?kind=evaluate_agent")
    reward = page.wait_for_selector(S["launch_field"].format(name="reward_model_id"))
    assert reward.evaluate("n => n.tagName") == "SELECT"
    assert_no_console_errors(page)


def test_the_demonstrations_filter_takes_a_username(site: Site, pages) -> None:
    from support.browser import store_demonstrations

    site.user("cleo", "contractor")
    cora = store_demonstrations(site, "cora", 2, steps=20)
    store_demonstrations(site, "cleo", 1, steps=20)
    page = pages.signed_in("otto")
    page.goto("/admin/demonstrations")
    page.wait_for_selector("[data-demo]")
    field = "[data-filter-contractor]"
    for typed in ("cora", "CORA", str(site.users["cora"])):
        page.fill(field, typed)
        page.click("[data-demo-filters] button[type=submit]")
        page.wait_for_function("document.querySelectorAll('[data-demo]').length === 2")
        shown = page.eval_on_selector_all("[data-demo]", "fs => fs.map(f => +f.dataset.demo)")
        assert sorted(shown) == sorted(cora), (typed, shown)
        assert "cora" in page.inner_text("[data-demo] figcaption")
    page.fill(field, "nobody")
    page.click("[data-demo-filters] button[type=submit]")
    error = page.wait_for_selector("[data-page-error]:not([hidden])")
    assert "nobody" in error.inner_text() and error.get_attribute("data-error-code") == (
        "unknown_contractor"
    )
    names = page.eval_on_selector_all(
        "[data-contractor-names] option", "os => os.map(o => o.value)"
    )
    assert {"cora", "cleo"} <= set(names)
    assert_no_console_errors(page)


PLOTS = """async () => {
  await import('/static/js/plots.js');
  const line = document.createElement('line-plot');
  line.setAttribute('x-label', 'step');
  document.body.prepend(line);
  line.style.display = 'block'; line.style.width = '420px';
  line.series = [{name: 'train', points: [[0, 3], [250, 2], [500, 1.5], [750, 1.2], [1000, 1]]},
    {name: 'test_mean_frame', points: [[1000, 1.1]]}, {name: 'nothing', points: []}];
  const bars = document.createElement('bar-plot');
  document.body.prepend(bars);
  bars.style.display = 'block'; bars.style.width = '420px';
  const counts = [...Array(100)].map((_, i) => (i === 0 ? 500 : i % 7 === 0 ? 1 : 0));
  bars.histogram = {counts, edges: [...Array(101).keys()]};
  const small = document.createElement('bar-plot');
  document.body.prepend(small);
  small.style.display = 'block'; small.style.width = '420px';
  small.histogram = {counts: [1, 3, 0, 2], edges: [0, 1, 2, 3, 4]};
  const box = (n) => n.getBoundingClientRect();
  const xTicks = [...line.querySelectorAll('[data-tick=x]')];
  const ticksOf = (p) => [...p.querySelectorAll('[data-tick=y]')]
    .map((t) => ({text: t.textContent, y: box(t).y + box(t).height / 2}));
  const barsOf = (p) => [...p.querySelectorAll('rect[data-bar]')]
    .map((r) => ({value: +r.dataset.bar, ...box(r).toJSON()}));
  return {
    legend: [...line.querySelectorAll('[data-legend]')].map((t) => t.dataset.legend),
    dots: line.querySelectorAll('[data-series-dot]').length,
    lastTickRight: box(xTicks[xTicks.length - 1]).right,
    plotRight: box(line.querySelector('svg')).right,
    small: {ticks: ticksOf(small), bars: barsOf(small)},
    many: {ticks: ticksOf(bars), bars: barsOf(bars)},
  };
}"""


def test_plots_draw_what_they_list_and_fit_their_ticks(site: Site, pages) -> None:
    page = pages.signed_in("otto")
    page.goto("/admin/contractors")
    got = page.evaluate(PLOTS)
    # The one-point series is drawn (a dot) and listed; the empty one is neither.
    assert got["legend"] == ["train", "test_mean_frame"] and got["dots"] == 1, got["legend"]
    assert got["lastTickRight"] <= got["plotRight"] + 0.5, got
    for name in ("small", "many"):
        ticks, bars = got[name]["ticks"], got[name]["bars"]
        assert all(t["text"].isdigit() for t in ticks), (name, ticks)
        top = min(t["y"] for t in ticks)  # the top tick's line (screen y grows downwards)
        for bar in bars:
            assert bar["width"] >= 1.9, (name, bar)
            if bar["value"]:
                assert bar["height"] >= 1.9 and bar["y"] >= top - 0.5, (name, bar, top)
    assert [t["text"] for t in got["small"]["ticks"]] == ["0", "1", "2", "3"]
    screenshot(page, "plots-legend-ticks-bars")
    assert_no_console_errors(page)


def test_the_contractors_week_chart_is_visible(site: Site, pages) -> None:
    page = pages.signed_in("otto")
    page.goto("/admin/contractors")
    chart = page.wait_for_selector("[data-week]")
    assert chart.is_visible()
    size = chart.bounding_box()
    assert size and size["height"] >= 20 and size["width"] >= 7 * 8, size
    assert len(chart.query_selector_all("[data-week-day]")) == 7
    for day in chart.query_selector_all("[data-week-day]"):
        assert day.bounding_box()["height"] >= 2
    screenshot(page, "contractors-week-chart")
    assert_no_console_errors(page)


def test_a_running_jobs_log_streams_onto_the_page(site: Site, pages) -> None:
    from backend.jobs import queue

    job_id = _running(site, "evaluate_agent", {"preset": "tiny"})
    lease = LEASES[job_id]
    early = "\n".join(f"early line {i}" for i in range(400))
    with site.db() as session:
        queue.heartbeat(session, lease, lease_seconds=3600, log_text=early)
    page = pages.signed_in("otto")
    page.goto(f"/admin/jobs/{job_id}")
    page.wait_for_function(
        "document.querySelector('[data-job-logs]').textContent.includes('early line 399')"
    )
    # More than the 300 lines the job detail's tail holds: the whole log so far.
    assert "early line 0\n" in page.inner_text("[data-job-logs]")
    with site.db() as session:
        queue.heartbeat(session, lease, lease_seconds=3600, log_text="a new line")
    page.wait_for_function(
        "document.querySelector('[data-job-logs]').textContent.endsWith('a new line')",
        timeout=10_000,
    )
    assert page.inner_text("[data-job-logs]").count("early line 399") == 1
    assert_no_console_errors(page)
