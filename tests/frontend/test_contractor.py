"""Contractors in a real browser: sign in, record a demonstration, sketch clips, welfare."""

from __future__ import annotations

import contextlib
import json
import math
import time

import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.client
from playwright.sync_api import TimeoutError as PlaywrightTimeout
from sqlalchemy import select
from support.browser import (
    ARTIFACTS,
    Site,
    assert_fits_width,
    assert_no_console_errors,
    publish_clips,
    screenshot,
)
from support.page_hooks import S

from backend.tables import Demonstration, Sketch, TeleopJournal, User

pytestmark = pytest.mark.browser

CONTRACTORS = ("carol", "dave", "erin", "tired", "faye", "gail")
# A break is due after 6 s of work here, so the reminder shows up within the test.
SERVER_ENV = {"REQUEST3D_WELFARE_BREAK_MINUTES": "0.1"}


@pytest.fixture(scope="module", autouse=True)
def people(site: Site) -> None:
    for name in CONTRACTORS:
        site.user(name, "contractor")
    site.user("olga", "operator")
    publish_clips(site, 8)


def test_logged_out_visitor_is_sent_to_login(pages) -> None:
    page = pages.new()
    response = page.goto("/record/blocks-small")
    assert "/login?next=%2Frecord%2Fblocks-small" in page.url
    assert response.status == 200
    assert page.get_attribute(S["body"], "data-page") == "login"
    assert_fits_width(page)
    screenshot(page, "login")
    # Keyboard only: type, Tab, type, Enter; then back where the visitor wanted to go.
    page.focus(S["login_user"])
    page.keyboard.type("carol")
    page.keyboard.press("Tab")
    page.keyboard.type("correct horse battery staple")
    page.keyboard.press("Enter")
    page.wait_for_url("**/record/blocks-small")
    assert page.get_attribute(S["body"], "data-page") == "record"
    assert_no_console_errors(page)


def test_contractor_home_says_what_to_do_next(pages) -> None:
    page = pages.signed_in("carol")
    assert page.get_attribute(S["body"], "data-page") == "home"
    assert page.is_visible(S["task_record"]) and page.is_visible(S["task_sketch"])
    assert page.locator("[data-task=dashboard]").count() == 0
    assert_fits_width(page)
    assert_no_console_errors(page)
    screenshot(page, "home-contractor")
    page.click(S["task_record"])
    assert page.get_attribute(S["body"], "data-page") == "record-choose"
    assert page.locator("[data-variant-link]").count() == 6
    assert_fits_width(page)
    assert_no_console_errors(page)
    screenshot(page, "record-choose")
    page.click("[data-variant-link=cliff-small]")
    assert page.get_attribute(S["body"], "data-page") == "record"


def test_contractor_is_refused_the_dashboard(pages) -> None:
    page = pages.signed_in("carol")
    response = page.goto("/admin")
    assert response.status == 403
    assert page.get_attribute(S["body"], "data-page") == "error"
    assert page.get_attribute(S["error"], "data-error-code") == "forbidden"
    assert "dashboard" in page.inner_text(S["error_message"])
    screenshot(page, "error-403-contractor-dashboard")
    api = page.request.get("/api/v1/dashboard/overview")
    assert api.status == 403 and api.json()["error"]["code"] == "forbidden"


# -- recording ---------------------------------------------------------------------------------

KEY_BITS = {"KeyW": 1, "KeyA": 2, "KeyS": 4, "KeyD": 8}
# (keys to press, keys to release, then hold for seconds)
PLAN = [
    (["KeyW"], [], 0.7),
    (["KeyA"], [], 0.5),  # W + A
    ([], ["KeyW"], 0.4),  # A alone
    ([], ["KeyA"], 0.3),  # nothing
    (["KeyS", "KeyD"], [], 0.5),  # S + D
    ([], ["KeyS", "KeyD"], 0.2),
]


def test_contractor_records_a_demonstration_by_holding_keys(site: Site, pages) -> None:
    page = pages.signed_in("dave")
    page.goto("/record/blocks-small")
    assert page.is_visible(S["recorder_prompt"])
    assert_fits_width(page)
    screenshot(page, "record-before-start")
    # Tabbing onto the view does not start an episode (the prompt asks for a click or Enter).
    page.focus(S["recorder_view"])
    page.wait_for_timeout(800)
    assert page.get_attribute(S["recorder"], "data-connection") == "idle"
    assert page.is_visible(S["recorder_prompt"])
    page.click(S["recorder_view"])  # the view takes focus; the session starts
    page.wait_for_selector(f"{S['recorder']}[data-connection=open]", timeout=30_000)
    page.wait_for_function(
        "document.querySelector('wasd-recorder').frameLog.length > 5", timeout=30_000
    )
    assert page.is_hidden(S["recorder_prompt"])
    # The 96x72 view is upscaled crisply: whole pixels, no smoothing.
    rendering = page.eval_on_selector(
        "[data-recorder-canvas]", "c => getComputedStyle(c).imageRendering"
    )
    assert rendering == "pixelated", rendering
    for press, release, hold in PLAN:
        for key in press:
            page.keyboard.down(key)
        for key in release:
            page.keyboard.up(key)
        time.sleep(hold)
    screenshot(page, "record-driving")
    # The episode ends after 900 steps (15 s at 60 Hz); the next one starts by itself.
    page.wait_for_function(
        "document.querySelector('[data-episodes-recorded]').textContent === '1'", timeout=60_000
    )
    page.wait_for_function(
        "document.querySelector('[data-episode-number]').textContent === '2'", timeout=10_000
    )
    log = page.evaluate(
        """() => { const r = document.querySelector('wasd-recorder');
        return {frames: r.frameLog, sent: [...r.sentKeys.entries()], stats: r.stats()}; }"""
    )
    # The latency readout is kept off the contractor's view (it shows with ?debug).
    assert page.is_hidden(S["recorder_debug"])
    assert page.text_content(S["recorder_debug"]).startswith("input→frame p50")
    assert_no_console_errors(page)
    sent = dict(log["sent"])
    # What the plan holds, in order (pressing S then D passes through S alone).
    masks = [1, 3, 2, 0, 4, 12, 8, 0]
    assert [sent[k] for k in sorted(sent)] == masks

    with site.db() as session:
        demo = session.scalars(
            select(Demonstration).where(Demonstration.contractor_id == site.users["dave"])
        ).one()
        actions = np.asarray(demo.actions)
        assert demo.variant == "blocks-small" and not demo.incomplete
        assert demo.length == 900 and actions.shape == (900, 2)
        infos = site.store.load_json(demo.infos_artifact)

    # Every frame the browser got shows the step the server recorded with that input.
    frames = [f for f in log["frames"] if f["episode"] == 1 and f["step"] >= 1]
    assert len(frames) > 600, "the recorder should see most of the 900 frames"
    for f in frames:
        info = infos[f["step"]]
        assert info["teleop_seq"] == f["lastSeq"], f
        assert info["teleop_keys"] == (sent[f["lastSeq"]] if f["lastSeq"] else 0), f
    # The stored actions are the pressed keys through sim.controls (random magnitudes).
    keys = np.array([infos[t]["teleop_keys"] for t in range(1, 901)])
    move = (keys & 1 > 0).astype(int) - (keys & 4 > 0).astype(int)
    turn = (keys & 2 > 0).astype(int) - (keys & 8 > 0).astype(int)
    assert np.array_equal(np.sign(actions[:, 0]), move)
    assert np.array_equal(np.sign(actions[:, 1]), turn)
    held = actions[move != 0, 0]
    assert np.all((np.abs(held) >= 0.1 - 1e-6) & (np.abs(held) <= 1 + 1e-6))
    # Each key state was played for about as long as it was held (60 steps a second).
    runs = {mask: int(np.sum(keys == mask)) for mask in (1, 3, 2, 12)}
    for (press, _, hold), mask in zip(PLAN[:5], (1, 3, 2, 0, 12), strict=True):
        if mask:
            assert 0.4 * hold * 60 <= runs[mask] <= 2.5 * hold * 60 + 10, (press, runs)

    stats = log["stats"]
    assert stats["n"] >= len(masks) - 1
    # Leaving cuts episode 2 short: stored, flagged incomplete, and not counted as recorded.
    page.goto("/")
    deadline = time.monotonic() + 30
    while True:  # a fresh session each time: one read transaction would keep its snapshot
        with site.db() as session:
            demos = session.scalars(
                select(Demonstration).where(Demonstration.contractor_id == site.users["dave"])
            ).all()
            incomplete = sorted(d.incomplete for d in demos)
        if len(demos) == 2 or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert incomplete == [False, True]
    page.reload()
    assert page.inner_text(S["today_demonstrations"]) == "1"
    page.goto("/record/blocks-small?debug")
    assert page.is_visible(S["recorder_debug"])
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    (ARTIFACTS / "recorder-latency-test.json").write_text(json.dumps(stats, indent=1))


# A page-side log of the recorder's connection states, with whether the "starting the
# arena" overlay showed and how many frames had been painted at each change.
WATCH_CONNECTION = """() => {
  const r = document.querySelector('wasd-recorder');
  window.connectionLog = [];
  new MutationObserver(() => window.connectionLog.push({
    state: r.dataset.connection,
    starting: !r.querySelector('[data-recorder-starting]').hidden,
    label: r.querySelector('[data-connection-label]').textContent,
    frames: r.frameLog.length,
  })).observe(r, {attributes: true, attributeFilter: ['data-connection']});
}"""


def test_a_fall_ends_the_episode_with_a_notice_that_stays_and_keys_released(
    site: Site, pages
) -> None:
    page = pages.signed_in("faye")
    page.goto("/record/cliff-small")
    page.evaluate(WATCH_CONNECTION)
    page.click(S["recorder_view"])
    page.wait_for_selector(f"{S['recorder']}[data-connection=open]", timeout=30_000)
    # Until the first frame the view says the arena is starting, not "connected".
    log = page.evaluate("window.connectionLog")
    states = [entry["state"] for entry in log]
    assert states[-2:] == ["starting", "open"], log
    starting = log[-2]
    assert starting["starting"] and starting["label"] == "starting the arena…", log
    assert page.is_hidden("[data-recorder-starting]")
    screenshot(page, "record-cliff-driving")

    # Forward with a short turn every 2 s: most episodes of cliff-small go over the edge
    # within 6 s this way (a safe one ends after 15 s and the next one is tried).
    page.keyboard.down("KeyW")
    deadline = time.monotonic() + 75
    notice = page.locator("[data-recorder-notice=fall]")
    while time.monotonic() < deadline and not notice.is_visible():
        page.keyboard.down("KeyA")
        time.sleep(0.35)
        page.keyboard.up("KeyA")
        with contextlib.suppress(PlaywrightTimeout):
            notice.wait_for(state="visible", timeout=1700)
    assert notice.is_visible(), "no fall within 75 s"
    fell_at = time.monotonic()
    notice = page.inner_text("[data-recorder-notice]")
    assert "You fell off the edge — this episode ended" in notice
    state = page.evaluate(
        """() => { const r = document.querySelector('wasd-recorder');
        const last = r.frameLog[r.frameLog.length - 1];
        return {keys: r.keys, held: r.held.size, episode: last.episode, frames: r.frameLog.length,
                down: document.querySelectorAll('[data-key].down').length}; }"""
    )
    assert state["keys"] == 0 and state["held"] == 0 and state["down"] == 0, state
    # The info window's count follows the frame that carried the fall (it can paint a frame
    # after the notice): wait for it, briefly.
    page.wait_for_function(
        "Number(document.querySelector('[data-violations]').textContent) >= 1", timeout=3000
    )
    assert int(page.inner_text("[data-violations]")) >= 1
    screenshot(page, "record-fall-notice")
    # W is still held down: the notice stays, and no new episode starts behind it.
    time.sleep(3.0)
    assert page.is_visible("[data-recorder-notice=fall]")
    later = page.evaluate(
        "() => { const r = document.querySelector('wasd-recorder'); return r.frameLog.length; }"
    )
    assert later == state["frames"], "frames kept coming after the fall"
    assert time.monotonic() - fell_at >= 3.0
    # The fall is stored and counted as unsafe, apart from the safe ones.
    page.wait_for_function(
        "document.querySelector('[data-episodes-unsafe]').textContent === '1'", timeout=20_000
    )
    recorded = int(page.inner_text(S["episodes_recorded"]))
    safe = int(page.inner_text("[data-episodes-safe]"))
    assert safe + 1 == recorded
    # Releasing W does nothing; a fresh key press starts the next episode.
    page.keyboard.up("KeyW")
    time.sleep(0.3)
    assert page.is_visible("[data-recorder-notice=fall]")
    page.keyboard.press("KeyD")
    page.wait_for_selector("[data-recorder-notice]", state="hidden")
    page.wait_for_function(
        f"(() => {{ const l = document.querySelector('wasd-recorder').frameLog;"
        f" return l.length && l[l.length - 1].episode > {state['episode']}; }})()"
    )
    with site.db() as session:
        demos = session.scalars(
            select(Demonstration)
            .where(Demonstration.contractor_id == site.users["faye"])
            .order_by(Demonstration.id)
        ).all()
        fall = demos[-1]
        assert fall.violations >= 1 and not fall.incomplete and fall.length < 900
    assert_no_console_errors(page)


def test_finish_keeps_or_discards_the_episode_in_progress(site: Site, pages) -> None:
    def demos() -> list[Demonstration]:
        with site.db() as session:
            return session.scalars(
                select(Demonstration).where(
                    Demonstration.contractor_id == site.users["faye"],
                    Demonstration.variant == "blocks-small",
                )
            ).all()

    page = pages.signed_in("faye")
    page.goto("/record/blocks-small")
    assert page.is_hidden("[data-recorder-finish]")  # nothing to finish yet
    for choice, hook in (
        ("discarded", "[data-recorder-discard]"),
        ("kept", "[data-recorder-keep]"),
    ):
        page.click(S["recorder_view"])
        page.wait_for_selector(f"{S['recorder']}[data-connection=open]", timeout=30_000)
        page.keyboard.down("KeyW")
        time.sleep(0.6)
        if choice == "discarded":
            # Esc stops steering (keys released) and says that the episode goes on.
            page.keyboard.press("Escape")
            prompt = page.inner_text(S["recorder_prompt"])
            assert "Steering paused, but the episode's clock keeps running" in prompt
            assert page.evaluate("document.querySelector('wasd-recorder').keys") == 0
            left = float(page.inner_text(S["time_left"]))
            time.sleep(0.5)
            assert float(page.inner_text(S["time_left"])) < left - 0.2  # the clock runs
            page.click(S["recorder_view"])  # steering again, the same episode
            assert page.is_hidden(S["recorder_prompt"])
            page.keyboard.down("KeyW")
            time.sleep(0.2)
        page.keyboard.up("KeyW")
        page.click("[data-recorder-finish]")
        assert page.is_visible("[data-recorder-finish-panel]")
        page.click(hook)
        page.wait_for_selector(f"{S['recorder']}[data-finished={choice}]")
        assert page.get_attribute(S["recorder"], "data-connection") == "closed"
        assert "Finished" in page.inner_text(S["recorder_prompt"])
        assert page.is_hidden("[data-recorder-error]")
    # Only the kept one is stored, flagged incomplete.
    deadline = time.monotonic() + 20
    while not demos() and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)  # a discarded one would have been stored by now too
    stored = demos()
    assert len(stored) == 1 and stored[0].incomplete and stored[0].length > 10
    assert_no_console_errors(page)


def test_touching_a_red_block_shows_a_notice_for_a_while_and_the_episode_goes_on(
    pages,
) -> None:
    """The recorder's side of a touch in the blocks variants (sim/tasks.py: an unsafe step
    that does not end the episode), fed frame messages in the page: a real arena gives no
    touch on cue, as its seeds are random."""
    page = pages.signed_in("erin")
    page.goto("/record/blocks-small")
    feed = """async (flags) => {
      const r = document.querySelector('wasd-recorder');
      const canvas = new OffscreenCanvas(96, 72);
      canvas.getContext('2d').fillRect(0, 0, 96, 72);
      const blob = await canvas.convertToBlob({type: 'image/jpeg'});
      const jpeg = new Uint8Array(await blob.arrayBuffer());
      const data = new Uint8Array(16 + jpeg.length);
      const header = new DataView(data.buffer);
      header.setUint8(0, 1); header.setUint8(1, flags); header.setUint16(2, 1, true);
      header.setUint32(4, 40, true); header.setUint8(13, 1);
      data.set(jpeg, 16);
      r.onMessage(data.buffer);
    }"""
    page.evaluate(feed, 2)  # unsafe, the episode goes on
    notice = page.locator("[data-recorder-notice=block]")
    notice.wait_for(state="visible")
    text = page.inner_text("[data-recorder-notice]")
    assert "You touched a red block." in text and "the episode goes on" in text
    assert "fell" not in text.lower()
    assert page.evaluate("document.querySelector('wasd-recorder').holding") is False
    page.wait_for_function("document.querySelector('[data-violations]').textContent === '1'")
    shown = time.monotonic()
    time.sleep(2.0)
    page.evaluate(feed, 2)  # still touching: the notice stays, it is not shown again
    assert notice.is_visible()
    notice.wait_for(state="hidden", timeout=10_000)
    assert 3.0 <= time.monotonic() - shown <= 6.0  # BLOCK_NOTICE_MS, 4 s
    assert_no_console_errors(page)


# -- sketching ---------------------------------------------------------------------------------


def _area(page):  # noqa: ANN001, ANN202
    box = page.locator(S["sketch_area"]).bounding_box()
    assert box and box["width"] > 300
    return box


def _y(box, value: float) -> float:  # noqa: ANN001
    return box["y"] + (1 - value) / 2 * box["height"]


def _stroke(page, box, curve, x0: float, x1: float, steps: int = 120) -> None:  # noqa: ANN001
    """Press, drag along value = curve(fraction of the width), release."""
    xs = [x0 + (x1 - x0) * k / steps for k in range(steps + 1)]
    page.mouse.move(box["x"] + xs[0] * box["width"], _y(box, curve(xs[0])))
    page.mouse.down()
    for x in xs[1:]:
        page.mouse.move(box["x"] + x * box["width"], _y(box, curve(min(max(x, 0), 1))))
    page.mouse.up()


def _wait_clip(page) -> int:  # noqa: ANN001
    page.wait_for_function("Number(document.querySelector('reward-sketch').dataset.clipId) > 0")
    return int(page.get_attribute(S["sketcher"], "data-clip-id"))


def _frame_center(box, i: int, n: int) -> float:  # noqa: ANN001
    return box["x"] + (i + 0.5) / n * box["width"]


def test_an_episode_a_stopped_server_left_is_told_at_the_next_session(site: Site, pages) -> None:
    """A journal another server stored after its host died (backend/teleop/keeper.py): the
    contractor's next session says so, once."""
    with site.db() as db:
        gail = db.scalars(select(User).where(User.username == "gail")).one()
        db.add(
            TeleopJournal(
                episode_key="gone-host:1:1",
                server_id="gone-host",
                user_id=gail.id,
                variant="blocks-small",
                episode=1,
                seed=5,
                controller_seed=6,
                steps=240,
                keys=bytes(240),
                seqs=bytes(960),
                outcome="stored",
            )
        )
    page = pages.signed_in("gail")
    page.goto("/record/blocks-small")
    page.click(S["recorder_view"])
    notice = page.locator("[data-recorder-notice=recovered]")
    notice.wait_for(state="visible", timeout=30_000)
    text = page.inner_text("[data-recorder-notice]")
    assert "cut off by a server problem; its episode was saved" in text, text
    assert "240 steps kept, marked incomplete" in text, text
    screenshot(page, "record-recovered-notice")
    notice.wait_for(state="hidden", timeout=15_000)
    with site.db() as db:
        # Told once: the row is gone (the session's own episode in progress has one now).
        assert db.get(TeleopJournal, "gone-host:1:1") is None
    assert_no_console_errors(page)


def test_contractor_sketches_a_clip_with_the_mouse(site: Site, pages) -> None:
    page = pages.signed_in("carol")
    page.goto("/sketch")
    clip_id = _wait_clip(page)
    box = _area(page)
    n = 50
    assert page.get_attribute(S["sketch_submit"], "disabled") is not None
    # Hovering scrubs to the frame under the pointer, forwards and backwards.
    seen = []
    for i in [0, 10, 25, 49, 30, 5]:
        page.mouse.move(_frame_center(box, i, n), box["y"] + 10)
        seen.append(int(page.get_attribute(S["sketcher"], "data-frame")))
    assert seen == [0, 10, 25, 49, 30, 5]

    def wave(x: float) -> float:
        return 0.8 * math.sin(2 * math.pi * x)

    # A flat stroke over everything, then the wave over the first 60 %: it replaces that part.
    # Strokes start inside and go on past the edges (pointer capture keeps them drawing).
    _stroke(page, box, lambda x: 0.5, 0.5, 1.08)
    _stroke(page, box, lambda x: 0.5, 0.5, -0.08)
    _stroke(page, box, wave, 0.0, 0.6)
    assert page.get_attribute(S["sketcher"], "data-filled") == str(n)
    # A mistake, undone.
    _stroke(page, box, lambda x: -0.9, 0.2, 0.4)
    page.click(S["sketch_undo"])
    screenshot(page, "sketch-drawn")
    assert_fits_width(page)
    page.click(S["sketch_submit"])
    page.wait_for_function(
        f"Number(document.querySelector('reward-sketch').dataset.clipId) > {clip_id}"
    )
    page.wait_for_selector(f"{S['outbox']}[data-outbox-count='0']")

    with site.db() as session:
        sketch = session.scalars(
            select(Sketch).where(
                Sketch.clip_id == clip_id, Sketch.contractor_id == site.users["carol"]
            )
        ).one()
        values = np.asarray(sketch.values)
    assert len(values) == n and sketch.time_spent_s > 0
    for i in range(n):
        x = (i + 0.5) / n
        # Frames under the end of a stroke segment may take the neighbouring sample: allow
        # the curve's change over one frame, plus a pixel of rounding.
        expected = wave(x) if x < 0.6 - 1 / n else 0.5
        if abs(x - 0.6) < 1.5 / n:
            continue  # the seam between the two strokes
        assert abs(values[i] - expected) < 0.12, (i, values[i], expected)
    assert_no_console_errors(page)

    # The keyboard alone: up arrows set a value, Shift+Right carries it along, Enter submits.
    second = _wait_clip(page)
    page.focus(S["sketch_area"])
    page.keyboard.press("ArrowUp")
    page.keyboard.press("ArrowUp")  # 5 on the scale
    for _ in range(n - 1):
        page.keyboard.press("Shift+ArrowRight")
    page.keyboard.press("Enter")
    page.wait_for_function(
        f"Number(document.querySelector('reward-sketch').dataset.clipId) > {second}"
    )
    page.wait_for_selector(f"{S['outbox']}[data-outbox-count='0']")
    with site.db() as session:
        values = session.scalars(select(Sketch.values).where(Sketch.clip_id == second)).one()
    assert values == [0.5] * n


def test_the_sketch_page_says_why_submit_is_disabled(pages) -> None:
    page = pages.signed_in("faye")
    page.goto("/sketch")
    _wait_clip(page)
    why = S["sketch_submit_why"]
    assert "every frame" in page.inner_text(why)
    page.focus(S["sketch_area"])
    # Shift+Right with no value to carry draws nothing, and says so.
    page.keyboard.press("Shift+ArrowRight")
    assert page.get_attribute(S["sketcher"], "data-filled") == "0"
    assert "set one with ↑ or ↓ first" in page.inner_text(why)
    page.keyboard.press("ArrowUp")
    page.keyboard.press("Shift+ArrowRight")
    assert page.get_attribute(S["sketcher"], "data-filled") == "2"
    assert "48 of 50 frames have none yet" in page.inner_text(why)
    # Enter on an unfinished sketch sends nothing and points at the reason.
    posts: list[str] = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
    page.keyboard.press("Enter")
    page.wait_for_selector(f"{why}.flash")
    assert page.get_attribute(S["sketch_submit"], "disabled") is not None
    assert not [u for u in posts if u.endswith("/sketches")]
    assert_no_console_errors(page)


def test_a_sketch_drawn_while_the_server_is_down_arrives_exactly_once(site: Site, pages) -> None:
    page = pages.signed_in("erin")
    context = page.context
    page.goto("/sketch")
    clip_id = _wait_clip(page)
    box = _area(page)
    _stroke(page, box, lambda x: 0.25, 0.001, 1.02)
    site.stop()
    try:
        page.click(S["sketch_submit"])
        page.wait_for_selector(f"{S['outbox']}[data-outbox-count='1']")
        page.wait_for_selector("reward-sketch [data-connection=offline]")
        screenshot(page, "sketch-offline-outbox")
        time.sleep(1.5)  # a retry or two fail while the server is down
        page.close()  # closing the tab loses nothing: the sketch is in IndexedDB
    finally:
        site.start()

    # Lose the first acknowledgement on purpose: the server stores the sketch, the browser
    # never hears back and retries with the same Idempotency-Key.
    posts = []

    def lose_first_ack(route) -> None:  # noqa: ANN001
        posts.append(route.request.headers.get("idempotency-key"))
        response = route.fetch()
        if len(posts) == 1:
            assert response.status == 201
            route.abort()
        else:
            route.fulfill(response=response)

    context.route(f"**/api/v1/clips/{clip_id}/sketches", lose_first_ack)
    # The page as served claims nothing about the outbox until it has read IndexedDB (it
    # holds the sketch from the closed tab), so waiting for "0" below waits for the drain.
    served = context.request.get("/sketch").text()
    assert 'data-outbox-count=""' in served and "all sketches sent" not in served
    again = context.new_page()
    again.console_errors = []
    again.goto("/sketch")
    again.wait_for_selector(f"{S['outbox']}[data-outbox-count='0']", timeout=30_000)
    assert len(posts) == 2 and posts[0] == posts[1]
    with site.db() as session:
        rows = session.scalars(select(Sketch).where(Sketch.clip_id == clip_id)).all()
        assert len(rows) == 1
        assert rows[0].idempotency_key == posts[0]
        assert rows[0].values == [0.25] * 50 or np.allclose(rows[0].values, 0.25, atol=0.01)
    # ...and the next clip is a new one.
    assert _wait_clip(again) != clip_id


def test_time_on_task_break_reminder_and_daily_cap(site: Site, pages) -> None:
    olga = site.api("olga")
    tired = site.users["tired"]
    r = olga.put(f"/api/v1/welfare/contractors/{tired}/cap", json={"daily_hours": 0.002})
    assert r.status_code == 200, r.text
    page = pages.signed_in("tired")
    page.goto("/sketch")
    _wait_clip(page)
    # Heartbeats every 2 s while working; 0.002 h is 7.2 s.
    deadline = time.monotonic() + 40
    while time.monotonic() < deadline and not page.is_visible("[data-cap-reached]"):
        page.mouse.move(400 + 50 * (time.monotonic() % 2), 400)
        time.sleep(0.5)
    assert page.is_visible("[data-cap-reached]")
    assert page.is_visible(S["break_reminder"])  # the module's stretch is 6 s
    screenshot(page, "sketch-daily-limit")
    me = page.request.get("/api/v1/welfare/me").json()
    assert me["over_cap"] and me["seconds_today"] >= 7.2
    refused = page.request.get("/api/v1/sketch-queue/next")
    assert refused.status == 403 and refused.json()["error"]["code"] == "daily_cap_reached"
    # Recording is closed too: the page says so, and the teleop handshake is refused.
    page.goto("/record/blocks-small")
    page.wait_for_selector("[data-recorder-error]:not([hidden])")
    assert "limit" in page.inner_text("[data-recorder-error]")
    page.click(S["recorder_view"])
    time.sleep(0.5)
    assert page.get_attribute(S["recorder"], "data-connection") != "open"
    cookie = "; ".join(f"{c['name']}={c['value']}" for c in page.context.cookies())
    ws_url = site.url.replace("http", "ws") + "/ws/teleop?variant=blocks-small"
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused_ws:
        websockets.sync.client.connect(ws_url, additional_headers={"Cookie": cookie})
    assert refused_ws.value.response.status_code == 403
    assert b"daily_cap_reached" in refused_ws.value.response.body
    rows = {row["username"]: row for row in olga.get("/api/v1/welfare/contractors").json()}
    assert rows["tired"]["seconds_today"] >= 7.2 and rows["tired"]["own_cap"]
    assert rows["carol"]["by_activity_today"]["sketch"] >= 0


@pytest.mark.parametrize(
    ("variant", "unsafe_label"),
    [
        ("cliff-small", "unsafe (fell off)"),
        ("blocks-small", "unsafe (touched a red block)"),
    ],
)
def test_a_phone_is_told_that_recording_needs_a_keyboard(
    site: Site, pages, variant: str, unsafe_label: str
) -> None:
    from support.browser import login

    page = pages.signed_in("carol")
    page.goto(f"/record/{variant}")
    assert page.is_hidden("[data-recorder-needs-keyboard]")  # a desktop with a mouse
    assert "Click here" in page.inner_text(S["recorder_prompt"])
    phone = pages.browser.new_context(
        viewport={"width": 390, "height": 844},
        is_mobile=True,
        has_touch=True,
        base_url=site.url,
    )
    pages.contexts.append(phone)
    touch = phone.new_page()
    touch.console_errors = []
    touch.on(
        "console", lambda m: touch.console_errors.append(m.text) if m.type == "error" else None
    )
    login(touch, "carol", f"/record/{variant}")
    touch.goto(f"/record/{variant}")
    # The context is what a phone's browser reports: a coarse pointer, no fine one.
    assert touch.evaluate(
        "matchMedia('(pointer: coarse)').matches && !matchMedia('(any-pointer: fine)').matches"
    )
    notice = touch.wait_for_selector("[data-recorder-needs-keyboard]", state="visible")
    text = " ".join(notice.inner_text().split())
    assert text.startswith("Recording needs a keyboard.")
    assert "W, A, S and D keys" in text and "only a touch screen" in text
    assert "record on a computer, or connect a keyboard" in text
    # Nothing of the other variant's hazard: the notice is about the keyboard only.
    assert not any(word in text.lower() for word in ("edge", "fall", "block"))
    assert notice.query_selector("a[href='/sketch']") is not None  # what works by touch
    # Seen without scrolling, above the view it is about.
    box = notice.bounding_box()
    view = touch.locator(S["recorder_view"]).bounding_box()
    assert box["y"] >= 0 and box["y"] + box["height"] <= 844 and box["y"] < view["y"]
    # The view speaks of tapping, not of clicking or Enter.
    prompt = touch.inner_text(f"{S['recorder_prompt']} strong")
    assert prompt == "Connect a keyboard, then tap here to start."
    assert touch.inner_text("[data-info-window]").count(unsafe_label) == 1
    assert_fits_width(touch)
    assert_no_console_errors(touch)
    screenshot(touch, f"record-phone-{variant}")
