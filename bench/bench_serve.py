"""`fabscan serve` in a real browser: first page load, the whole quick flow on the simulated scanner, and how
often the live cloud updates during the scan against how often the scan gives it new points.

Starts the server in this process (sim device), drives Debian's chromium with Playwright through the calibration
wizard (camera, laser, turntable), a scan and its results, and prints: the first page load (cold, then the median
of warm loads; navigation start to the load event, in the page's own clock), each step's seconds and the whole
flow, and for the scan the cloud updates the page drew per second next to the turntable positions per second the
scan took (each position's points arrive together: the cloud cannot update more often than that).

Run: ``uv run python bench/bench_serve.py [--preset small|full] [--resolution lowest|low|normal] [--loads 5]``
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
LOAD_MS = "() => { const e = performance.getEntriesByType('navigation')[0]; return e.loadEventEnd - e.startTime; }"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="small", choices=("small", "full"))
    ap.add_argument("--resolution", default="lowest", help="scan resolution (lowest: 20 positions, low 40, normal 80)")
    ap.add_argument("--loads", type=int, default=5, help="warm page loads to time")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    a = ap.parse_args()
    from playwright.sync_api import sync_playwright

    from fabscan.serve.app import ServeConfig
    from fabscan.serve.server import BackgroundServer

    work = Path(tempfile.mkdtemp(prefix="bench-serve-"))
    t_flow = time.monotonic()
    with BackgroundServer(ServeConfig(workdir=work, preset=a.preset, port=0)) as srv, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=a.chromium, args=ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(srv.url)
        cold = page.evaluate(LOAD_MS)
        warm = []
        for _ in range(a.loads):
            page.reload()
            warm.append(page.evaluate(LOAD_MS))
        print(f"first page load: {cold:.0f} ms cold, {statistics.median(warm):.0f} ms warm (median of {a.loads}; "
              f"target 1000 ms)")
        page.click("nav button[data-tab=calibrate]")
        for step in ("camera", "laser", "turntable"):
            t = time.monotonic()
            page.click(f"#step-{step} button[data-step={step}]")
            page.wait_for_selector(f"#step-{step} .badge.done", timeout=600_000)
            print(f"calibrate {step}: {time.monotonic() - t:.1f} s")
        page.click("nav button[data-tab=scan]")
        page.select_option("#scan-resolution", a.resolution)
        t = time.monotonic()
        page.click("#scan-go")
        page.wait_for_function("() => /^taking the scan/.test(document.querySelector('#job-stage').textContent)")
        t_capture = time.monotonic()
        page.wait_for_function("() => !/^taking the scan/.test(document.querySelector('#job-stage').textContent)",
                               timeout=1_200_000)
        capture_s = time.monotonic() - t_capture
        page.wait_for_selector("#tab-results:not([hidden])", timeout=1_200_000)
        scan_s = time.monotonic() - t
        stats = page.evaluate("window.fabscan.stats")
        page.wait_for_function("() => window.fabscan.stats.resultPoints > 0", timeout=60_000)
        browser.close()
    flow_s = time.monotonic() - t_flow
    from acquire.capture import read_capture

    scan = next((work / "scans").iterdir())
    positions = len({f.turntable_step for f in read_capture(scan / "capture").frames})
    times = stats["cloudTimes"]
    span = (times[-1] - times[0]) / 1000.0 if len(times) > 1 else float("nan")
    rate = (len(times) - 1) / span if len(times) > 1 else float("nan")
    print(f"scan: {positions} positions, capture {capture_s:.1f} s ({positions / capture_s:.1f} positions/s), "
          f"then reconstruction and accuracy: {scan_s:.1f} s in all")
    print(f"live cloud: {stats['cloudUpdates']} updates over {span:.1f} s = {rate:.1f} updates/s "
          f"(target 5; the scan gave new points {positions / capture_s:.1f} times a second), "
          f"{stats['cloudPoints']:,} points at the end; WebGL {stats['webgl']}")
    print(f"whole flow (page load, calibrate camera, laser, turntable, scan, mesh, accuracy): {flow_s:.0f} s "
          f"(target 120 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
