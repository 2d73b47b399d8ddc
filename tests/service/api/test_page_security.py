"""The web page and the API documentation in a real browser with their
Content-Security-Policy enforced: both work, load nothing from another site and break no
rule of their policy. Skipped when Playwright or /usr/bin/chromium is missing."""

from __future__ import annotations

from pathlib import Path

import pytest
from demo_index import BuiltIndex, copy_index
from live_server import running_server
from test_browser import CHROMIUM, CHROMIUM_ARGS

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason=f"{CHROMIUM} is not installed")


def test_the_page_and_the_docs_work_under_their_policy(
    built_index: BuiltIndex, tmp_path: Path
) -> None:
    index = copy_index(built_index.path, tmp_path / "index")
    query = next(q for q in built_index.collection.queries if q.image_id == "chelsea.jpg")
    with running_server(index) as server, sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            messages: list[str] = []
            foreign: list[str] = []
            page.on("console", lambda message: messages.append(message.text))
            page.on("pageerror", lambda exc: messages.append(str(exc)))
            page.on(
                "request",
                lambda request: (
                    None
                    if request.url.startswith((server.url, "data:", "blob:"))
                    else foreign.append(request.url)
                ),
            )
            page.goto(server.url + "/")
            page.wait_for_selector(
                "#stats:has-text('images')", timeout=60_000
            )  # the script ran and fetched
            # Its views: a search, a hit's matches, "more like this", a metadata box; with a
            # key, thumbnails are drawn from blob: URLs.
            page.fill("#api-key", "any-key")
            page.dispatch_event("#api-key", "change")
            page.set_input_files("#query-file", str(query.path))
            page.wait_for_selector('#query-canvas[data-state="done"]', timeout=60_000)
            page.click("#results li.hit button.matches")
            page.wait_for_selector('#matches-canvas[data-state="shown"]')
            page.click('#results li.hit[data-image-id="chelsea.jpg"]')
            page.wait_for_selector('#query-info[data-image-id="chelsea.jpg"]')
            page.wait_for_selector('#query-canvas[data-state="done"]', timeout=60_000)
            page.click("#tab-browse")
            page.click('#grid .card[data-image-id="coins.jpg"] summary')
            page.wait_for_selector('#grid .card[data-image-id="coins.jpg"] textarea')
            page.goto(server.url + "/docs")
            page.wait_for_selector(
                ".swagger-ui .opblock-summary-path", timeout=60_000
            )  # Swagger UI drew the API
            assert page.locator(".swagger-ui .opblock").count() >= 7
        finally:
            browser.close()
    assert not [m for m in messages if "Content Security Policy" in m or "Refused" in m], messages
    assert not foreign
