"""`fabscan serve` in a real browser (Debian's chromium, Playwright): the simulated scanner's whole quick flow
clicked through — calibrate camera, laser and turntable in the wizard, a quick scan whose cloud grows on the
page, the results' downloads opened as PLY and STL — and the first page load."""

from __future__ import annotations

import time

import numpy as np
import trimesh

from fabscan.serve.app import ServeConfig
from fabscan.serve.server import BackgroundServer


def _wait_job(page, timeout_s: float) -> dict:
    """Wait until the page's job bar shows the job ended; its last snapshot."""
    page.wait_for_function("() => document.querySelector('#job-stage').textContent.match(/^(done|failed|cancelled)/)",
                           timeout=timeout_s * 1000)
    return page.evaluate("() => document.querySelector('#job-stage').textContent")


def test_quick_flow_in_the_browser(browser, tmp_path, artifacts):
    t_flow = time.monotonic()
    with BackgroundServer(ServeConfig(workdir=tmp_path / "work", preset="small", port=0)) as srv:
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        t = time.monotonic()
        page.goto(srv.url)
        load_s = time.monotonic() - t
        page.wait_for_function("() => window.fabscan.stats.previewFrames > 2", timeout=20_000)
        page.screenshot(path=artifacts / "1-preview.png")

        page.click("nav button[data-tab=calibrate]")
        times = {}
        for step in ("camera", "laser", "turntable"):
            t = time.monotonic()
            page.click(f"#step-{step} button[data-step={step}]")
            page.wait_for_selector(f"#step-{step} .badge.done", timeout=120_000)
            times[step] = time.monotonic() - t
            assert "RMS" in page.inner_text(f"#step-{step}") or "1σ" in page.inner_text(f"#step-{step}")
        page.screenshot(path=artifacts / "2-calibrated.png", full_page=True)
        assert page.locator("#step-camera .plots img").count() >= 2

        page.click("nav button[data-tab=scan]")
        page.select_option("#scan-resolution", "lowest")  # 20 positions
        t = time.monotonic()
        page.click("#scan-go")
        page.wait_for_function("() => window.fabscan.stats.cloudPoints > 500", timeout=120_000)
        page.screenshot(path=artifacts / "3-scanning.png")
        page.wait_for_selector("#tab-results:not([hidden])", timeout=180_000)  # the scan's results open at its end
        times["scan"] = time.monotonic() - t
        stats = page.evaluate("window.fabscan.stats")
        page.wait_for_function("() => window.fabscan.stats.resultPoints > 1000", timeout=30_000)
        page.wait_for_selector("#dl-stl", timeout=10_000)
        page.screenshot(path=artifacts / "4-results.png", full_page=True)

        with page.expect_download() as d:
            page.click("#dl-ply")
        ply = trimesh.load(d.value.path(), file_type="ply")
        with page.expect_download() as d:
            page.click("#dl-stl")
        stl = trimesh.load(d.value.path(), file_type="stl")
        with page.expect_download() as d:
            page.click("#dl-obj")
        obj = trimesh.load(d.value.path(), file_type="obj", force="mesh")
        page.check("input[name=view][value=mesh]")
        page.wait_for_function("() => window.fabscan.stats.resultFaces > 1000", timeout=30_000)
        page.screenshot(path=artifacts / "5-mesh.png")
        result_points = page.evaluate("window.fabscan.stats.resultPoints")
    flow_s = time.monotonic() - t_flow

    assert not errors, errors
    assert stats["webgl"] is True
    assert stats["cloudUpdates"] >= 3 and stats["cloudPoints"] > 500  # the cloud grew during the scan
    assert result_points > 1000
    assert len(ply.vertices) == result_points  # a small scan: every point is shown
    assert np.all(np.isfinite(ply.vertices)) and ply.vertices[:, 2].max() > 50  # the cone, 80 mm high
    assert stl.is_watertight and stl.volume > 0
    assert len(obj.faces) == len(stl.faces) and abs(obj.volume - stl.volume) < 1e-6 * stl.volume
    gaps = np.diff(stats["cloudTimes"]) / 1000.0
    print(f"\nfirst page load {load_s:.2f} s; calibrate camera {times['camera']:.0f} s, laser {times['laser']:.0f} s, "
          f"turntable {times['turntable']:.0f} s; scan + reconstruction {times['scan']:.0f} s; whole flow {flow_s:.0f} s; "
          f"{stats['cloudUpdates']} cloud updates, median gap {np.median(gaps) if len(gaps) else float('nan'):.2f} s")
    assert load_s < 3.0  # target 1 s on a quiet machine (bench/bench_serve.py); CI shares its cores


def test_the_page_works_with_a_token_and_shows_nothing_without_it(browser, tmp_path, artifacts):
    cfg = ServeConfig(workdir=tmp_path / "work", preset="small", port=0, token="browser-test-token-0123456789")
    with BackgroundServer(cfg) as srv:
        page = browser.new_page()
        r = page.goto(srv.base + "/")
        assert r.status == 401 and "token" in page.inner_text("body")
        assert page.goto(srv.base + "/static/app.js").status == 401
        page.goto(srv.url)  # with ?token=: the page, its scripts (by the cookie it set) and both sockets
        page.wait_for_function("() => window.fabscan.stats.previewFrames > 1 && window.fabscan.stats.events > 0",
                               timeout=20_000)
        assert "fabscan-sim" in page.inner_text("#device-status")
        page.screenshot(path=artifacts / "with-token.png")
