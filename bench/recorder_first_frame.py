"""How long `<wasd-recorder>` shows a black view after the click that starts it.

Starts fresh `request3d serve` processes (SQLite, a temporary data folder, a free port, so
no arena process is running yet), signs a contractor in with Debian's Chromium (headless,
Playwright), opens ``/record/<variant>``, waits ``--read`` seconds (a person reading the
page before clicking), clicks the view, and reads the page's timestamps (performance clock):
the click, the WebSocket's ``open``, the ``hello`` message, the first frame message's
arrival and the moment the first frame is drawn (the recorder's ``data-connection`` turns
``open``). A second session then follows in the same page (finish, click again): the arena
process and the variant's arena are warm by then.

Each round runs two servers one after the other on the same machine: ``off`` with
``REQUEST3D_TELEOP_PREPARE=false`` (the service before the record page prepared an arena:
the click starts the arena process) and ``on`` with ``true`` (the default: opening the page
does, ``TeleopHub.prepare``). Rounds alternate the order. Prints JSON (every sample, and
medians per arm).

    .venv/bin/python bench/recorder_first_frame.py --rounds 3 --read 6

docs/benchmarks.md ("First frame after the click") has the results.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from common import cpu_model  # bench/common.py

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the browser tests' Chromium flags, a real server

from support.browser import CHROMIUM_ARGS, PASSWORD  # noqa: E402
from support.server import start_server, stop_server  # noqa: E402

# Page-side timestamps: every WebSocket the page opens, and the recorder's state changes.
TIMESTAMPS = """
window.firstFrameLog = {sockets: []};
const Native = window.WebSocket;
window.WebSocket = class extends Native {
  constructor(...args) {
    super(...args);
    const entry = {created: performance.now()};
    window.firstFrameLog.sockets.push(entry);
    this.addEventListener("open", () => { entry.open = performance.now(); });
    this.addEventListener("message", (event) => {
      const key = typeof event.data === "string" ? "hello" : "frame";
      if (entry[key] === undefined) entry[key] = performance.now();
    });
  }
};
document.addEventListener("pointerdown", (event) => {
  if (!event.target.closest("[data-recorder-view]")) return;
  (window.firstFrameLog.clicks ||= []).push(performance.now());
}, true);
document.addEventListener("DOMContentLoaded", () => {
  const r = document.querySelector("wasd-recorder");
  if (!r) return;
  new MutationObserver(() => {
    if (r.dataset.connection === "open") {
      (window.firstFrameLog.painted ||= []).push(performance.now());
    }
  }).observe(r, {attributes: true, attributeFilter: ["data-connection"]});
});
"""


def make_contractor(data_dir: Path) -> None:
    from backend.accounts import create_user
    from backend.core.db import make_engine, make_sessionmaker, transaction
    from backend.tables import Role

    engine = make_engine(f"sqlite:///{data_dir / 'request3d.db'}")
    with transaction(make_sessionmaker(engine)) as session:
        create_user(session, username="bench", role=Role.contractor, password=PASSWORD)
    engine.dispose()


def session_times(log: dict, index: int) -> dict:
    """Milliseconds from the click of session ``index`` to each event of its WebSocket."""
    click = log["clicks"][index]
    socket = [s for s in log["sockets"] if s["created"] >= click][0]
    out = {
        "ws_open": socket["open"] - click,
        "hello": socket["hello"] - click,
        "first_frame_arrived": socket["frame"] - click,
        "first_frame_drawn": [t for t in log["painted"] if t >= click][0] - click,
    }
    return {k: round(v, 1) for k, v in out.items()}


def one_run(browser, variant: str, read_s: float, prepare: bool) -> dict:  # noqa: ANN001
    """Both sessions' times on a fresh server."""
    with tempfile.TemporaryDirectory(prefix="r3d-first-frame-") as tmp:
        data_dir = Path(tmp)
        server = start_server(
            data_dir,
            extra_env={
                "REQUEST3D_EMBEDDED_WORKER": "false",
                "REQUEST3D_WELFARE_DAILY_HOURS_CAP": "0",
                "REQUEST3D_TELEOP_PROCESSES": "1",
                "REQUEST3D_TELEOP_PREPARE": "true" if prepare else "false",
            },
        )
        try:
            make_contractor(data_dir)
            context = browser.new_context(viewport={"width": 1280, "height": 720})
            context.add_init_script(TIMESTAMPS)
            page = context.new_page()
            page.goto(f"{server.url}/login?next=/record/{variant}")
            page.fill("[data-login-form] input[name=username]", "bench")
            page.fill("[data-login-form] input[name=password]", PASSWORD)
            page.click("[data-login-submit]")
            page.wait_for_url(f"**/record/{variant}")
            page.wait_for_selector("wasd-recorder[data-connection=idle]")
            time.sleep(read_s)
            page.click("[data-recorder-view]")
            page.wait_for_selector("wasd-recorder[data-connection=open]", timeout=60_000)
            time.sleep(1.0)
            # A second session in the same page: warm process, warm arena.
            page.click("[data-recorder-finish]")
            page.click("[data-recorder-discard]")
            page.wait_for_selector("wasd-recorder[data-finished=discarded]")
            time.sleep(0.5)
            page.click("[data-recorder-view]")
            page.wait_for_selector("wasd-recorder[data-connection=open]", timeout=60_000)
            log = page.evaluate("window.firstFrameLog")
            context.close()
        finally:
            stop_server(server)
    return {"first": session_times(log, 0), "second": session_times(log, 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5, help="Runs of each arm.")
    parser.add_argument("--read", type=float, default=6.0, help="Seconds before the click.")
    parser.add_argument("--variant", default="cliff-small")
    parser.add_argument(
        "--chromium", default=os.environ.get("REQUEST3D_CHROMIUM", "/usr/bin/chromium")
    )
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    from playwright.sync_api import sync_playwright

    load = os.getloadavg()[0]
    runs: dict[str, list[dict]] = {"off": [], "on": []}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=args.chromium, args=CHROMIUM_ARGS)
        version = browser.version
        for i in range(args.rounds):
            for arm in ("off", "on") if i % 2 == 0 else ("on", "off"):
                result = one_run(browser, args.variant, args.read, prepare=arm == "on")
                runs[arm].append(result)
                print(arm, json.dumps(result), file=sys.stderr, flush=True)
        browser.close()

    def median(arm: str, which: str, key: str) -> float:
        return round(statistics.median(r[which][key] for r in runs[arm]), 1)

    keys = ("ws_open", "hello", "first_frame_arrived", "first_frame_drawn")
    summary = {
        arm: {which: {k: median(arm, which, k) for k in keys} for which in ("first", "second")}
        for arm in runs
    }
    print(
        json.dumps(
            {
                "rounds": args.rounds,
                "read_s": args.read,
                "variant": args.variant,
                "median_ms": summary,
                "runs": runs,
                "chromium": version,
                "cpu": cpu_model(),
                "cores": os.cpu_count(),
                "load_1min_at_start": round(load, 2),
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
