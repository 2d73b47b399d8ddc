"""The web page in headless Chromium (Playwright) against the real server.

Skipped when Playwright or /usr/bin/chromium is missing. Screenshots are written to
/tmp/viewfinder-search.png and /tmp/viewfinder-collection.png.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from demo_index import BuiltIndex
from live_server import running_server

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
FIRST_HIT_COLOUR = (0xE8, 0x55, 0x3D)  # COLORS[0] of the page

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason=f"{CHROMIUM} is not installed")


def _outline(h: np.ndarray, width: int, height: int) -> np.ndarray:
    corners = np.array([[0, 0, 1], [width, 0, 1], [width, height, 1], [0, height, 1]], float) @ h.T
    return corners[:, :2] / corners[:, 2:]


def test_search_and_browse_in_the_page(index_copy: Path, built_index: BuiltIndex) -> None:
    query = next(q for q in built_index.collection.queries if q.image_id == "chelsea.jpg")
    db_width, db_height = 451, 300  # skimage.data.chelsea()
    errors: list[str] = []
    with running_server(index_copy) as server, sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            # Its waits evaluate strings, which the page's policy forbids (test_page_security
            # checks it).
            page = browser.new_page(viewport={"width": 1280, "height": 900}, bypass_csp=True)
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(server.url + "/")
            page.wait_for_function(
                "document.getElementById('stats').textContent.includes('images')"
            )
            page.set_input_files("#query-file", str(query.path))
            page.wait_for_selector('#query-canvas[data-state="done"]', timeout=30_000)

            first = page.locator("#results li.hit").first
            assert first.get_attribute("data-image-id") == "chelsea.jpg"
            assert int(first.get_attribute("data-inliers")) >= 12
            canvas = page.locator("#query-canvas")
            drawn = json.loads(canvas.get_attribute("data-polygons"))
            assert drawn and drawn[0]["image_id"] == "chelsea.jpg" and drawn[0]["rank"] == 1
            truth = _outline(query.query_from_db, db_width, db_height)
            assert np.abs(np.array(drawn[0]["points"]) - truth).max() < 6.0
            # The outline is really on the canvas: sample the middle of each drawn edge.
            pts = np.array(drawn[0]["canvas_points"])
            for a, b in zip(pts, np.roll(pts, -1, axis=0), strict=True):
                x, y = (a + b) / 2
                pixel = page.evaluate(
                    "([x, y]) => Array.from(document.getElementById('query-canvas')"
                    ".getContext('2d')"
                    ".getImageData(Math.round(x) - 1, Math.round(y) - 1, 3, 3).data)",
                    [float(x), float(y)],
                )
                rgb = np.array(pixel, float).reshape(-1, 4)[:, :3]
                assert np.abs(rgb - FIRST_HIT_COLOUR).sum(axis=1).min() < 60, (x, y, rgb)
            page.wait_for_function(
                "Array.from(document.querySelectorAll('#results img'))"
                ".every((img) => img.complete && img.naturalWidth > 0)"
            )
            page.screenshot(path="/tmp/viewfinder-search.png", full_page=True)

            page.click("#tab-browse")
            page.wait_for_selector("#grid .card")
            cards = page.locator("#grid .card")
            assert cards.count() == len(built_index.collection.queries)
            assert f"of {len(built_index.collection.queries)}" in page.text_content("#page-info")
            page.wait_for_function(
                "Array.from(document.querySelectorAll('#grid img'))"
                ".every((img) => img.complete && img.naturalWidth > 0)"
            )
            page.screenshot(path="/tmp/viewfinder-collection.png", full_page=True)
        finally:
            browser.close()
    assert not errors
