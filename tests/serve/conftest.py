"""Helpers of the serve tests: the app on a work folder, Debian's chromium for the browser tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

CHROMIUM = os.environ.get("FABSCAN_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
ARTIFACTS = Path(os.environ.get("FABSCAN_TEST_ARTIFACTS", Path(__file__).resolve().parents[2] / "test-artifacts"))


@pytest.fixture
def browser():
    """A headless Debian chromium driven by Playwright; skipped with a message where either is missing."""
    if not Path(CHROMIUM).is_file():
        pytest.skip(f"no chromium at {CHROMIUM} (apt-get install chromium; .ci/run installs it)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (uv sync installs the dev group)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def artifacts(request, tmp_path) -> Path:
    """Where a test keeps its screenshots: test-artifacts/serve/TEST (git-ignored), else the tmp dir."""
    d = ARTIFACTS / "serve" / request.node.name
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        d = tmp_path / "artifacts"
        d.mkdir()
    return d
