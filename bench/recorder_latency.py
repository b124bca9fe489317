"""Input-to-frame latency of `<wasd-recorder>` in Chromium against a real server on loopback.

Starts `request3d serve` (SQLite, a temporary data folder, a free port), signs a contractor in
with Debian's Chromium (headless, Playwright), opens ``/record/<variant>``, focuses the view
and then changes the held keys ``--changes`` times, every 60-200 ms at random, as a person
does (W, A, S, D and combinations). The recorder measures each change from the key event's
timestamp to the moment the first frame the server stepped with it is drawn into the canvas
(``stats()`` of the element, see frontend/static/js/recorder.js); this script prints the
percentiles as JSON and, with ``--write-docs``, rewrites the block between the
``recorder_latency`` markers in docs/benchmarks.md. Goal (issue 7): p99 under 50 ms.

    .venv/bin/python bench/recorder_latency.py --changes 400 --write-docs
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import sys
import tempfile
import time
from pathlib import Path

from common import cpu_model  # bench/common.py
from noise import WakeupProbe  # bench/noise.py

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the browser tests' Chromium flags, a real server

from support.browser import CHROMIUM_ARGS, PASSWORD  # noqa: E402
from support.server import start_server, stop_server  # noqa: E402

KEY_STATES = [
    ["KeyW"],
    ["KeyW", "KeyA"],
    ["KeyA"],
    [],
    ["KeyW", "KeyD"],
    ["KeyD"],
    ["KeyS"],
    ["KeyS", "KeyA"],
    [],
]


def make_contractor(data_dir: Path) -> None:
    from backend.accounts import create_user
    from backend.core.db import make_engine, make_sessionmaker, transaction
    from backend.tables import Role

    engine = make_engine(f"sqlite:///{data_dir / 'request3d.db'}")
    with transaction(make_sessionmaker(engine)) as session:
        create_user(session, username="bench", role=Role.contractor, password=PASSWORD)
    engine.dispose()


def measure(url: str, variant: str, changes: int, chromium: str, seed: int) -> dict:
    from playwright.sync_api import sync_playwright

    rng = random.Random(seed)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
        version = browser.version
        page = browser.new_context(viewport={"width": 1280, "height": 720}).new_page()
        page.goto(f"{url}/login?next=/record/{variant}")
        page.fill("[data-login-form] input[name=username]", "bench")
        page.fill("[data-login-form] input[name=password]", PASSWORD)
        page.click("[data-login-submit]")
        page.wait_for_url(f"**/record/{variant}")
        page.click("[data-recorder-view]")
        page.wait_for_selector("wasd-recorder[data-connection=open]", timeout=60_000)
        page.wait_for_function(
            "document.querySelector('wasd-recorder').frameLog.length > 60", timeout=60_000
        )
        held: set[str] = set()
        with WakeupProbe() as probe:
            for i in range(changes):
                wanted = set(KEY_STATES[i % len(KEY_STATES)])
                if wanted == held:
                    wanted = {"KeyW"} if held != {"KeyW"} else set()
                for key in sorted(held - wanted):
                    page.keyboard.up(key)
                for key in sorted(wanted - held):
                    page.keyboard.down(key)
                held = wanted
                time.sleep(rng.uniform(0.06, 0.2))
            for key in sorted(held):
                page.keyboard.up(key)
            time.sleep(0.5)
        stats = page.evaluate("document.querySelector('wasd-recorder').stats()")
        browser.close()
    stats["chromium"] = version
    assert probe.result is not None
    stats["probe"] = probe.result
    return stats


def write_docs(block: str) -> None:
    path = REPO / "docs" / "benchmarks.md"
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    begin, end = "<!-- recorder_latency:begin -->", "<!-- recorder_latency:end -->"
    if begin in text:
        text = re.sub(
            re.escape(begin) + ".*?" + re.escape(end), begin + "\n" + block + end, text, flags=re.S
        )
    else:
        text = text.rstrip() + f"\n\n## Browser\n\n{begin}\n{block}{end}\n"
    path.write_text(text)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--changes", type=int, default=400, help="Key changes to time.")
    parser.add_argument("--variant", default="blocks-small")
    parser.add_argument(
        "--chromium", default=os.environ.get("REQUEST3D_CHROMIUM", "/usr/bin/chromium")
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write-docs", action="store_true", help="Update docs/benchmarks.md.")
    args = parser.parse_args()

    sys.path.insert(0, str(REPO))
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="r3d-latency-") as tmp:
        data_dir = Path(tmp)
        server = start_server(
            data_dir,
            extra_env={
                "REQUEST3D_EMBEDDED_WORKER": "false",
                "REQUEST3D_WELFARE_DAILY_HOURS_CAP": "0",
            },
        )
        try:
            make_contractor(data_dir)
            stats = measure(server.url, args.variant, args.changes, args.chromium, args.seed)
        finally:
            stop_server(server)
    samples = stats.pop("samples")
    result = {
        "changes": args.changes,
        "measured": stats["n"],
        "p50_ms": round(stats["p50"], 1),
        "p95_ms": round(stats["p95"], 1),
        "p99_ms": round(stats["p99"], 1),
        "max_ms": round(stats["max"], 1),
        "mean_ms": round(sum(samples) / max(len(samples), 1), 1),
        "arrival_p50_ms": round(stats["arrival"]["p50"], 1),
        "arrival_p99_ms": round(stats["arrival"]["p99"], 1),
        "frames": stats["frames"],
        "chromium": stats["chromium"],
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "load_1min_at_start": round(load, 2),
        "variant": args.variant,
        "probe": stats["probe"].as_dict(),
    }
    probe_line = stats["probe"].summary()
    print(json.dumps(result, indent=1))
    if args.write_docs:
        goal = "met" if result["p99_ms"] < 50 else "NOT met"
        block = (
            "| key changes timed | p50 | p95 | p99 | max | mean | frame arrived: p50 / p99 |\n"
            "|---:|---:|---:|---:|---:|---:|---:|\n"
            f"| {result['measured']} | {result['p50_ms']} ms | {result['p95_ms']} ms | "
            f"{result['p99_ms']} ms | {result['max_ms']} ms | {result['mean_ms']} ms | "
            f"{result['arrival_p50_ms']} / {result['arrival_p99_ms']} ms |\n\n"
            f"Machine: {result['cpu']}, {result['cores']} cores, 1-min load average at start "
            f"{result['load_1min_at_start']} (shared); Chromium {result['chromium']} headless "
            f"(Debian, `--disable-gpu`), server and browser on the same machine over loopback, "
            f"variant `{result['variant']}`, 60 Hz teleop. Goal p99 < 50 ms: **{goal}**.\n"
            f"During the timed inputs, the {probe_line}.\n"
        )
        write_docs(block)
    return 0


if __name__ == "__main__":
    sys.exit(main())
