"""Operators in a real browser: the dashboard pages, a tiny training job, the probe, caps."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import pytest
from support.browser import (
    Site,
    assert_fits_width,
    assert_no_console_errors,
    publish_clips,
    screenshot,
    store_demonstrations,
)
from support.models import save_untrained_tiny_models
from support.page_hooks import S

from backend.pages import ADMIN_SECTIONS

pytestmark = pytest.mark.browser


def _register_tiny_models(site: Site, dataset_id: int) -> dict[str, int]:
    """Save untrained tiny models with models.checkpoint and register them (store.registry)."""
    from backend.store.registry import record_evaluation, register_model

    with tempfile.TemporaryDirectory() as tmp:
        dyn_dir, ens_dir = save_untrained_tiny_models(Path(tmp))
        dyn_hash, rew_hash = site.store.put_dir(dyn_dir), site.store.put_dir(ens_dir)
        results = _evaluate_mpc(site, dyn_dir, ens_dir)
    with site.db() as session:
        dyn = register_model(
            session,
            kind="dynamics",
            checkpoint_artifact=dyn_hash,
            preset="tiny",
            name="tiny dynamics (untrained)",
            source_dataset_id=dataset_id,
        )
        rew = register_model(
            session, kind="reward", checkpoint_artifact=rew_hash, preset="tiny", name="tiny reward"
        )
        # As the evaluate_agent job promotes it: the summary, results.json in the store.
        mpc = record_evaluation(
            session,
            kind="agent",
            policy="mpc",
            variant="cliff-small",
            model_id=rew.id,
            metrics={
                "summary": results["summary"],
                "artifacts": {"results_json": site.store.put_file(EVAL_OUT(site) / "results.json")},
            },
            job_id=EVAL_JOB_ID,
        )
        record_evaluation(
            session,
            kind="agent",
            policy="random",
            variant="cliff-small",
            metrics={
                "summary": {
                    "apples_eaten": {"median": 1.0, "p25": 0.6, "p75": 1.2},
                    "violations": {"median": 48.0, "p25": 40.0, "p75": 55.0},
                }
            },
        )
        return {"dynamics": dyn.id, "reward": rew.id, "evaluation": mpc.id}


EVAL_JOB_ID = 4242  # the evaluation's files sit where an evaluate_agent job keeps them


def EVAL_OUT(site: Site) -> Path:  # noqa: N802
    return site.server.data_dir / "jobs" / str(EVAL_JOB_ID) / "out"


def _evaluate_mpc(site: Site, dynamics_dir: Path, reward_dir: Path) -> dict:
    """A tiny real MPC evaluation (models.evaluation.run): episodes and counterfactuals."""
    from models.evaluation import EvaluationConfig, run
    from models.mpc import MPCConfig

    config = EvaluationConfig(
        variant="cliff-small",
        agent="mpc",
        episodes=2,
        run_seeds=(0,),
        reward_members=(0,),
        max_steps=24,
        mpc=MPCConfig(num_samples=8, horizon=12, replan_every=12, counterfactuals=2),
        num_threads=1,
    )
    return run(config, out_dir=EVAL_OUT(site), dynamics_dir=dynamics_dir, reward_dir=reward_dir)


def _record_object_check(site: Site, model_id: int) -> dict:
    """An open-loop object check of the dynamics model, as evaluate_dynamics records it: real
    arena frames, 'predicted' here by a copy two steps stale (the page shows what is stored)."""
    from support.browser import arena_frames

    from backend.store.registry import record_evaluation
    from models.objects import object_metrics

    frames, _, _ = arena_frames("cliff-small", 14, seed=7)
    objects = object_metrics(frames[None, 2], frames[None, 3:13], frames[None, 1:11]).to_dict()
    with site.db() as session:
        record_evaluation(session, kind="dynamics", metrics={"objects": objects}, model_id=model_id)
    return objects


@pytest.fixture(scope="module")
def data(site: Site) -> dict:
    from backend.store.datasets import create_dataset
    from backend.store.demonstrations import DemonstrationFilter

    site.user("otto", "operator")
    site.user("cora", "contractor")
    demos = store_demonstrations(site, "cora", 6, steps=70)
    with site.db() as session:
        dataset = create_dataset(
            session,
            name="cliff safe",
            selection=DemonstrationFilter(safe_only=False),
            test_fraction=0.34,
            split_seed=0,
        )
        dataset_id = dataset.id
    models = _register_tiny_models(site, dataset_id)
    models["objects"] = _record_object_check(site, models["dynamics"])
    clips = publish_clips(site, 3, seed=50)
    cora = site.api("cora")
    for _ in range(2):  # two sketches through the real queue
        lease = cora.get("/api/v1/sketch-queue/next").json()
        values = [((i % 10) - 5) / 10 for i in range(lease["clip"]["length"])]
        r = cora.post(
            lease["submit_url"],
            json={"values": values},
            headers={"Idempotency-Key": f"k-{lease['clip_id']}"},
        )
        assert r.status_code == 201, r.text
    return {"demos": demos, "dataset_id": dataset_id, "models": models, "clips": clips}


def test_every_dashboard_page_renders(site: Site, data: dict, pages) -> None:
    page = pages.signed_in("otto")
    assert page.is_visible("[data-task=dashboard]")
    for path, name, _ in ADMIN_SECTIONS:
        page.goto(path)
        page.wait_for_load_state("networkidle")
        assert page.get_attribute(S["body"], "data-page") == name
        assert page.get_attribute(f"[data-admin-link='{name}']", "aria-current") == "page"
        if name == "admin-overview":
            page.wait_for_selector(S["variant_row"].format(variant="cliff-small"))
            assert "6" in page.inner_text(S["variant_row"].format(variant="cliff-small"))
        elif name == "admin-demonstrations":
            page.wait_for_selector(S["video_grid_item"])
            assert page.locator(S["video_grid_item"]).count() == 6
            page.wait_for_selector(S["heatmap"])
            assert int(page.get_attribute("[data-hist=noop_count]", "data-total")) == 6
            page.wait_for_function(
                "[...document.querySelectorAll('[data-video-grid] video')]"
                ".some(v => v.readyState >= 2 && v.currentTime > 0)"
            )
        elif name == "admin-models":
            page.click(f"[data-model-open='{data['models']['dynamics']}']")
            img = page.wait_for_selector("[data-rollout]")
            page.wait_for_function("(img) => img.complete && img.naturalWidth > 0", arg=img)
            # The object check beside the strip: one row per horizon, model / copy.
            objects = data["models"]["objects"]
            table = f"[data-model-objects='{data['models']['dynamics']}']"
            page.wait_for_selector(f"{table} [data-objects-horizon]")
            assert page.locator(f"{table} [data-objects-horizon]").count() == 3  # 1, 5, 10
            row = page.inner_text(f"{table} [data-objects-horizon='5']")
            iou = objects["model"][1]["iou"], objects["copy"][1]["iou"]
            assert " / ".join("–" if v is None else f"{v:.2f}" for v in iou) in row
            seen = objects["model"][1].get("entering_seen_share")
            cell = page.inner_text(f"{table} [data-objects-horizon='5'] [data-entering-seen]")
            assert cell == ("–" if seen is None else f"{seen:.2f}")
            # The strip scrolls sideways rather than being cut off.
            assert (
                page.evaluate("getComputedStyle(document.querySelector('.strip-scroll')).overflowX")
                == "auto"
            )
        elif name == "admin-sketches":
            page.wait_for_selector("[data-sketch-grid] figure")
            assert page.locator("[data-sketch-grid] figure").count() == 2
            page.select_option("[data-ranking-model]", str(data["models"]["reward"]))
            page.click("[data-ranking-form] button")
            page.wait_for_selector("[data-ranked]")
            assert page.locator("[data-ranked]").count() == 2
            page.click("[data-ranked] [data-resketch]")
            page.wait_for_selector("[data-ranked] [data-resketch][disabled]")
        elif name == "admin-evaluations":
            page.wait_for_selector("[data-eval-row]")
            assert page.locator("[data-eval-plot=apples_eaten] rect").count() >= 2
            # Separate violations where the results count them; "–" for older results.
            mpc_row = data["models"]["evaluation"]
            assert page.inner_text(f"[data-eval-events='{mpc_row}']").startswith("0 [0, 0]")
            assert "–" in [c.inner_text() for c in page.locator("[data-eval-events]").all()]
            page.click(f"[data-eval-row='{data['models']['evaluation']}'] button")
            page.wait_for_selector("[data-eval-episode]")
            assert page.locator("[data-eval-episode]").count() == 2
            page.click("[data-eval-play='r0-s0/0']")
            page.wait_for_function(
                "document.querySelector('[data-eval-video]').readyState >= 2", timeout=30_000
            )
            page.click("[data-eval-cf='r0-s0/0']")
            strip = page.wait_for_selector("[data-replan] img")
            page.wait_for_function("(i) => i.complete && i.naturalWidth > 0", arg=strip)
            assert page.locator("[data-replan]").count() == 2  # 24 steps, a replan every 12
        elif name == "admin-contractors":
            page.wait_for_selector(S["contractor_row"].format(username="cora"))
        elif name == "admin-datasets":
            page.wait_for_selector("[data-dataset-row]")
            page.fill("[data-dataset-name]", "safe only")
            page.check("[data-dataset-safe]")
            page.wait_for_function(
                "document.querySelector('[data-dataset-preview]').textContent.includes('6 dem')"
            )
            page.click("[data-dataset-create]")
            page.wait_for_selector("[data-dataset-row]:nth-child(2)")
            page.click("[data-dataset-row] button")  # the newest: its split
            page.wait_for_selector("[data-dataset-split]")
        elif name == "admin-rounds":
            page.wait_for_selector("[data-round-row]")  # the fixture's round of clips
            page.select_option("[data-round-objective]", "max_reward")
            page.fill("[data-round-clips]", "2")
            page.select_option("[data-round-preset]", "tiny")
            page.click("[data-round-create]")
            page.wait_for_selector("[data-round-job]")
            job_id = page.get_attribute("[data-round-job]", "data-round-job")
            job = site.api("otto").get(f"/api/v1/jobs/{job_id}").json()
            assert (
                job["kind"] == "synthesize_queries" and job["config"]["objective"] == "max_reward"
            )
            assert job["config"]["reward_model_id"] == data["models"]["reward"]
            site.api("otto").post(
                f"/api/v1/jobs/{job_id}/cancel"
            )  # the job itself is not tested here
        page.wait_for_load_state("networkidle")
        assert_fits_width(page)
        assert_no_console_errors(page)
        screenshot(page, name)


def test_operator_launches_a_tiny_training_job_and_watches_it(
    site: Site, data: dict, pages
) -> None:
    page = pages.signed_in("otto")
    page.goto("/admin/jobs")
    page.wait_for_selector(S["launch_kind"])
    page.select_option(S["launch_kind"], "train_dynamics")
    presets = page.eval_on_selector_all(f"{S['launch_preset']} option", "o => o.map(x => x.value)")
    assert "tiny" in presets, presets
    page.select_option(S["launch_preset"], "tiny")
    page.select_option(S["launch_field"].format(name="dataset_id"), str(data["dataset_id"]))
    # Report every 2 steps (the tiny preset says 10) so the curve moves within seconds.
    page.fill(S["launch_field"].format(name="log_every"), "2")
    assert_fits_width(page)
    screenshot(page, "admin-jobs-launch-form")
    page.click(S["launch_submit"])
    page.wait_for_function(
        "location.pathname !== '/admin/jobs' || !document.querySelector("
        "'[data-launch-error]').hidden"
    )
    assert page.is_hidden(S["launch_error"]), page.inner_text(S["launch_error"])
    page.wait_for_url("**/admin/jobs/*")
    assert page.get_attribute(S["body"], "data-page") == "admin-job"
    job_id = int(page.url.rsplit("/", 1)[1])
    # Progress and the loss curve appear and then move on while the job runs.
    page.wait_for_function(
        f'Number(document.querySelector("{S["job_progress"]}").dataset.progress) > 0',
        timeout=180_000,
    )
    curve = S["job_curve"].format(group="losses")
    page.wait_for_function(
        f'Number(document.querySelector("{curve}")?.dataset.points || 0) >= 2', timeout=120_000
    )
    points = int(page.get_attribute(curve, "data-points"))
    progress = float(page.get_attribute(S["job_progress"], "data-progress"))
    page.wait_for_function(
        f'Number(document.querySelector("{curve}").dataset.points) > {points}', timeout=120_000
    )
    assert float(page.get_attribute(S["job_progress"], "data-progress")) >= progress
    assert "train_dynamics" in page.inner_text("[data-job-header]")
    assert_fits_width(page)
    screenshot(page, "admin-job-running")
    assert_no_console_errors(page)
    # Cancel it (the test needs to see it run, not finish): the worker stops the subprocess.
    if page.is_visible(S["job_cancel"]):
        page.once("dialog", lambda dialog: dialog.accept())  # cancelling asks first
        page.click(S["job_cancel"])
        page.wait_for_function(
            "['cancelled', 'succeeded']"
            ".includes(document.querySelector('job-monitor').dataset.status)",
            timeout=60_000,
        )
    job = site.api("otto").get(f"/api/v1/jobs/{job_id}").json()
    assert job["kind"] == "train_dynamics" and job["config"]["preset"] == "tiny"
    assert job["config"]["log_every"] == 2 and job["config"]["dataset_id"] == data["dataset_id"]
    assert any("losses/" in k for p in job["metrics_history"] for k in p["metrics"])


def test_probe_drives_the_learned_simulator(site: Site, data: dict, pages) -> None:
    page = pages.signed_in("otto")
    page.goto("/admin/probe")
    page.wait_for_selector("[data-probe-demonstration] option", state="attached")
    page.select_option("[data-probe-reward]", str(data["models"]["reward"]))
    page.fill("[data-probe-t]", "20")
    page.click("[data-probe-start]")
    page.wait_for_selector("probe-view[data-connection=open]", timeout=60_000)
    page.click("[data-probe-view]")
    page.keyboard.down("KeyW")
    page.wait_for_function("Number(document.querySelector('probe-view').dataset.step) > 10")
    page.keyboard.up("KeyW")
    assert page.inner_text("[data-probe-reward-value]") not in ("–", "no reward model")
    assert "step 20" in page.inner_text("[data-probe-start-info]")
    page.keyboard.press("KeyR")  # back to the start state
    page.wait_for_function("Number(document.querySelector('probe-view').dataset.step) < 5")
    assert int(page.get_attribute("[data-probe-plot]", "data-points")) > 0
    assert_fits_width(page)
    assert_no_console_errors(page)
    screenshot(page, "admin-probe-driving")
    # From a deployed agent's episode (the MPC evaluation), as the paper debugs failures.
    evaluation = data["models"]["evaluation"]
    page.goto(f"/admin/probe?evaluation={evaluation}&run=r0-s0&episode=1")
    page.wait_for_selector("[data-probe-episode] option", state="attached")
    page.click("[data-probe-start]")
    page.wait_for_function(
        "document.querySelector('[data-probe-start-info]').textContent.includes('evaluation')",
        timeout=60_000,
    )
    assert "episode 1" in page.inner_text("[data-probe-start-info]")
    page.click("[data-probe-view]")
    page.keyboard.down("KeyA")
    page.wait_for_function("Number(document.querySelector('probe-view').dataset.step) > 5")
    page.keyboard.up("KeyA")
    assert_no_console_errors(page)


def test_operator_caps_a_contractors_daily_hours(site: Site, data: dict, pages) -> None:
    page = pages.signed_in("otto")
    page.goto("/admin/contractors")
    row = S["contractor_row"].format(username="cora")
    page.wait_for_selector(row)
    page.fill(f"{row} {S['cap_input']}", "2.5")
    page.click(f"{row} [data-cap-save]")
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        rows = {
            r["username"]: r for r in site.api("otto").get("/api/v1/welfare/contractors").json()
        }
        if rows["cora"]["own_cap"]:
            break
        time.sleep(0.3)
    assert rows["cora"]["cap_hours"] == 2.5 and rows["cora"]["own_cap"]
    me = site.api("cora").get("/api/v1/welfare/me").json()
    assert me["cap_hours"] == 2.5 and not me["over_cap"]
