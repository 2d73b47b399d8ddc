"""The web page's views in headless Chromium (Playwright) against a real server: every
verified hit outlined in its colour, a hit's matches, "more like this", the filter box,
metadata edits with and without the API key, and the API's errors shown in the page.

The server serves a copy of the demo index to which a crop of `chelsea.jpg` was added
(`CROP_ID`, metadata `{"part": "centre"}`): the warped chelsea query then shows two
indexed images, both verified, and searching with `chelsea.jpg` finds the crop. Writes
need `KEY`. Screenshots go to `/tmp/web-shots/`. Skipped when Playwright or
/usr/bin/chromium is missing.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from demo_index import BuiltIndex, copy_index
from live_server import running_server
from test_browser import CHROMIUM, CHROMIUM_ARGS, _outline

import viewfinder

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason=f"{CHROMIUM} is not installed")

KEY = "page-test-key"
CROP_ID = "chelsea-centre.jpg"
CROP = (90, 40, 360, 260)  # x0, y0, x1, y1 of chelsea.jpg, px
CHELSEA_SIZE = (451, 300)  # skimage.data.chelsea(), px
SHOTS = Path("/tmp/web-shots")


@dataclass(frozen=True)
class Site:
    url: str
    browser: Any  # playwright Browser
    query: Path  # the warped chelsea photo
    query_from_db: np.ndarray  # (3, 3): chelsea.jpg pixels → query pixels


@dataclass(frozen=True)
class Browsing:
    page: Any  # playwright Page, on the site's web page
    errors: list[str]  # uncaught script errors
    requests: list[str]  # URLs the page requested


@pytest.fixture(scope="module")
def site(built_index: BuiltIndex, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    index = copy_index(built_index.path, tmp_path_factory.mktemp("page") / "index")
    photo = cv2.imread(str(built_index.collection.images_dir / "chelsea.jpg"))
    x0, y0, x1, y1 = CROP
    ok, jpeg = cv2.imencode(".jpg", photo[y0:y1, x0:x1])
    assert ok
    with viewfinder.open(index) as opened:
        opened.add(jpeg.tobytes(), image_id=CROP_ID, metadata={"part": "centre"})
    query = next(q for q in built_index.collection.queries if q.image_id == "chelsea.jpg")
    SHOTS.mkdir(parents=True, exist_ok=True)
    env = {"VIEWFINDER_API_KEYS": KEY}
    with running_server(index, env=env) as server, sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield Site(server.url, browser, query.path, query.query_from_db)
        finally:
            browser.close()


@pytest.fixture
def browsing(site: Site) -> Iterator[Browsing]:
    """A fresh browser context on the page (its waits evaluate strings, which the page's
    policy forbids: test_page_security checks the page under it)."""
    page = site.browser.new_page(viewport={"width": 1280, "height": 900}, bypass_csp=True)
    found = Browsing(page, [], [])
    page.on("pageerror", lambda exc: found.errors.append(str(exc)))
    page.on("request", lambda request: found.requests.append(request.url))
    page.goto(site.url + "/")
    page.wait_for_function("document.getElementById('stats').textContent.includes('images')")
    yield found
    page.close()


def _search(page: Any, action: Any) -> None:
    """Run `action` (which starts a search) and wait until the page has drawn its answer."""
    with page.expect_response(lambda r: "/v1/search" in r.url):
        action()
    page.wait_for_selector(
        '#query-canvas:is([data-state="done"], [data-state="error"])', state="attached"
    )


def _upload(page: Any, site: Site) -> None:
    _search(page, lambda: page.set_input_files("#query-file", str(site.query)))


def _hits(page: Any) -> list[dict[str, str]]:
    return page.eval_on_selector_all(
        "#results li.hit",
        "items => items.map(li => ({id: li.dataset.imageId, verified: li.dataset.verified,"
        " colour: getComputedStyle(li.querySelector('.rank')).backgroundColor,"
        " text: li.textContent}))",
    )


def _rgb(css: str) -> np.ndarray:
    """`rgb(r, g, b)` or `#rrggbb` as a float array."""
    if css.startswith("#"):
        return np.array([int(css[k : k + 2], 16) for k in (1, 3, 5)], float)
    return np.array([float(v) for v in css[css.index("(") + 1 : -1].split(",")[:3]])


def _pixels(page: Any, canvas: str, points: np.ndarray) -> np.ndarray:
    """`(N, 9, 3)`: the 3×3 RGB pixels around each canvas point."""
    data = page.evaluate(
        "([id, points]) => { const ctx = document.getElementById(id).getContext('2d');"
        " return points.map(([x, y]) => Array.from("
        "ctx.getImageData(Math.round(x) - 1, Math.round(y) - 1, 3, 3).data)); }",
        [canvas, points.tolist()],
    )
    return np.array(data, float).reshape(len(points), 9, 4)[:, :, :3]


def _wait_for_images(page: Any, selector: str) -> None:
    page.wait_for_function(
        f"Array.from(document.querySelectorAll({json.dumps(selector)}))"
        ".every((img) => img.complete && img.naturalWidth > 0)"
    )


def _crop_outline(query_from_db: np.ndarray) -> np.ndarray:
    """The crop's corners in query pixels: its pixels are chelsea.jpg's, shifted."""
    x0, y0, x1, y1 = CROP
    shift = np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1]], float)
    return _outline(query_from_db @ shift, x1 - x0, y1 - y0)


def test_every_verified_hit_is_outlined_in_its_colour(site: Site, browsing: Browsing) -> None:
    page = browsing.page
    _upload(page, site)
    hits = _hits(page)
    assert [h["id"] for h in hits[:2]] == ["chelsea.jpg", CROP_ID]
    assert [h["verified"] for h in hits] == ["true", "true"] + ["false"] * (len(hits) - 2)
    drawn = json.loads(page.get_attribute("#query-canvas", "data-polygons"))
    assert [(d["rank"], d["image_id"]) for d in drawn] == [(1, "chelsea.jpg"), (2, CROP_ID)]
    truths = [_outline(site.query_from_db, *CHELSEA_SIZE), _crop_outline(site.query_from_db)]
    for outline, truth, hit in zip(drawn, truths, hits[:2], strict=True):
        assert np.abs(np.array(outline["points"]) - truth).max() < 6.0, outline["image_id"]
        # Each outline is on the canvas in the colour of its card's rank badge.
        colour = _rgb(hit["colour"])
        assert np.abs(colour - _rgb(outline["color"])).max() < 1
        pts = np.array(outline["canvas_points"])
        middles = (pts + np.roll(pts, -1, axis=0)) / 2
        found = _pixels(page, "query-canvas", middles)
        assert (np.abs(found - colour).sum(axis=2).min(axis=1) < 60).all(), outline["image_id"]
    assert np.abs(_rgb(hits[0]["colour"]) - _rgb(hits[1]["colour"])).sum() > 100
    _wait_for_images(page, "#results img, #query-thumb")
    page.screenshot(path=str(SHOTS / "search-two-hits.png"), full_page=True)
    assert not browsing.errors


def test_a_hits_matches_are_drawn_between_the_two_images(site: Site, browsing: Browsing) -> None:
    page = browsing.page
    _upload(page, site)
    with httpx.Client(base_url=site.url, timeout=60) as client:
        answer = client.post(
            "/v1/search",
            params={"return_matches": "true"},
            files={"file": site.query.read_bytes()},
        ).json()
    hit = next(h for h in answer["results"] if h["image_id"] == CROP_ID)
    assert not page.is_visible("#matches-view")
    card = page.locator(f'#results li.hit[data-image-id="{CROP_ID}"]')
    card.locator("button.matches").click()
    page.wait_for_selector('#matches-canvas[data-state="shown"]')
    canvas = page.locator("#matches-canvas")
    assert canvas.get_attribute("data-image-id") == CROP_ID
    assert int(canvas.get_attribute("data-lines")) == len(hit["matches"]) >= 12
    assert card.locator("button.matches").text_content() == "hide matches"
    assert CROP_ID in page.text_content("#matches-caption")
    frames = json.loads(canvas.get_attribute("data-frames"))
    (qx, qy, qw, qh), (dx, dy, dw, dh) = frames["query"], frames["db"]
    query = answer["query"]
    assert qw / qh == pytest.approx(query["width"] / query["height"], rel=1e-6)
    assert dw / dh == pytest.approx(hit["width"] / hit["height"], rel=1e-6)
    assert dx > qx + qw  # side by side, the hit on the right
    # A dot in the hit's colour at both ends of every tenth match.
    pairs = np.array(hit["matches"])[::10]
    ends = np.concatenate(
        [
            pairs[:, :2] * [qw / query["width"], qh / query["height"]] + [qx, qy],
            pairs[:, 2:] * [dw / hit["width"], dh / hit["height"]] + [dx, dy],
        ]
    )
    colour = _rgb(canvas.get_attribute("data-color"))
    assert np.abs(colour - _rgb(_hits(page)[1]["colour"])).max() < 1
    centres = _pixels(page, "matches-canvas", ends)[:, 4]  # the dots are opaque
    assert (np.abs(centres - colour).sum(axis=1) < 30).all()
    _wait_for_images(page, "#results img, #query-thumb")
    page.screenshot(path=str(SHOTS / "matches.png"), full_page=True)
    card.locator("button.matches").click()
    assert not page.is_visible("#matches-view")
    assert not browsing.errors


def test_clicking_a_hit_searches_with_that_image(site: Site, browsing: Browsing) -> None:
    page = browsing.page
    _upload(page, site)
    _search(page, lambda: page.click('#results li.hit[data-image-id="chelsea.jpg"]'))
    assert page.get_attribute("#query-info", "data-image-id") == "chelsea.jpg"
    assert "More like chelsea.jpg" in page.text_content("#query-label")
    searched = [u for u in browsing.requests if "/v1/search" in u][-1]
    assert "image_id=chelsea.jpg" in searched and KEY not in searched
    hits = _hits(page)
    assert hits[0]["id"] == CROP_ID and hits[0]["verified"] == "true"
    assert "chelsea.jpg" not in [h["id"] for h in hits]  # the query itself is left out
    assert "part: centre" in hits[0]["text"]
    drawn = json.loads(page.get_attribute("#query-canvas", "data-polygons"))
    assert [d["image_id"] for d in drawn] == [CROP_ID]
    x0, y0, x1, y1 = CROP
    assert (
        np.abs(
            np.array(drawn[0]["points"]) - _outline(np.eye(3), x1 - x0, y1 - y0) - [x0, y0]
        ).max()
        < 6
    )
    # The query is chelsea.jpg's thumbnail, drawn in its frame.
    width, height = page.evaluate(
        "() => [document.getElementById('query-canvas').width,"
        " document.getElementById('query-canvas').height]"
    )
    assert width / height == pytest.approx(CHELSEA_SIZE[0] / CHELSEA_SIZE[1], abs=0.01)
    photo = _pixels(page, "query-canvas", np.array([[width / 2, height / 2]]))
    assert np.abs(photo - 204).max() > 10  # the photo, not the grey frame of a missing image
    _wait_for_images(page, "#results img, #query-thumb")
    page.screenshot(path=str(SHOTS / "more-like-this.png"), full_page=True)
    assert not browsing.errors


def test_the_filter_box_narrows_the_hits(site: Site, browsing: Browsing) -> None:
    page = browsing.page
    _upload(page, site)
    assert len(_hits(page)) > 2
    page.fill("#filter", "part:centre\n")
    _search(page, lambda: page.click("#search-again"))
    searched = [u for u in browsing.requests if "/v1/search" in u][-1]
    assert "filter=part%3Acentre" in searched
    hits = _hits(page)
    assert [(h["id"], h["verified"]) for h in hits] == [(CROP_ID, "true")]
    assert "filter part:centre" in page.text_content("#status")
    # Two terms, one a line: both must hold.
    page.fill("#filter", "part:centre\nyear:1999")
    _search(page, lambda: page.click("#search-again"))
    assert _hits(page) == []
    assert "No results" in page.text_content("#status")
    assert not browsing.errors


def test_the_apis_errors_are_shown_in_the_page(
    site: Site, browsing: Browsing, tmp_path: Path
) -> None:
    page = browsing.page
    page.fill("#filter", "no-colon")
    _upload(page, site)
    status = page.locator("#status")
    assert status.get_attribute("class") == "error"
    assert status.text_content().startswith("422 invalid_request: filter:")
    assert _hits(page) == [] and page.get_attribute("#query-canvas", "data-polygons") == "[]"
    text = tmp_path / "notes.jpg"
    text.write_text("not an image")
    page.fill("#filter", "")
    _search(page, lambda: page.set_input_files("#query-file", str(text)))
    assert status.text_content().startswith("422 invalid_image:")
    assert "Traceback" not in page.content()
    assert not browsing.errors


def test_metadata_is_edited_with_a_key_and_refused_without(site: Site, browsing: Browsing) -> None:
    page = browsing.page
    page.click("#tab-browse")
    card = page.locator('#grid .card[data-image-id="coins.jpg"]')
    card.locator("summary").click()
    assert card.locator("summary").text_content() == "metadata (none)"
    area = card.locator("textarea")
    assert json.loads(area.input_value()) == {}
    area.fill('{"shelf": "B", "year": 2024}')
    card.locator("button.save").click()
    status = card.locator(".md-actions .form-status")
    status.locator("text=/401/").wait_for()
    assert status.text_content().startswith("401 unauthorized: a valid API key is required")
    assert "error" in status.get_attribute("class")
    with httpx.Client(base_url=site.url) as client:
        assert client.get("/v1/images/coins.jpg").json()["metadata"] == {}

        area.fill("{not json")
        card.locator("button.save").click()
        assert status.text_content().startswith("Not JSON")

        page.fill("#api-key", KEY)
        page.dispatch_event("#api-key", "change")
        area.fill('{"shelf": "B", "year": 2024}')
        card.locator("button.save").click()
        status.locator("text=Saved").wait_for()
        assert client.get("/v1/images/coins.jpg").json()["metadata"] == {
            "shelf": "B",
            "year": 2024,
        }
    assert card.locator("summary").text_content() == "metadata (2 keys)"
    _wait_for_images(page, "#grid img")
    page.screenshot(path=str(SHOTS / "collection-metadata.png"), full_page=True)
    # The key stays in this tab's sessionStorage, never in a URL or in localStorage.
    stored = page.evaluate(
        "() => [sessionStorage.getItem('viewfinder-api-key'),"
        " localStorage.getItem('viewfinder-api-key')]"
    )
    assert stored == [KEY, None]
    assert not [u for u in browsing.requests if KEY in u]
    page.reload()
    assert page.input_value("#api-key") == KEY
    assert not browsing.errors
