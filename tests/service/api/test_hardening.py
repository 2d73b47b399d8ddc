"""Hostile input and storage faults through FastAPI's TestClient, on both backends: nothing
accepted is unreadable later, every integer is bounded, ambiguous forms are refused, faults
have clear answers, and the browser-facing headers and the OpenAPI document are true."""

from __future__ import annotations

import io
import json
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from demo_index import BuiltIndex
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mounts import fill, read_only_view, tmpfs
from PIL import Image
from pydantic import ValidationError
from sqlalchemy import event

from viewfinder.service.api.app import create_app
from viewfinder.service.api.schemas import MAX_LIMIT, MAX_MIN_INLIERS, MAX_OFFSET, MAX_TOP_K
from viewfinder.service.api.settings import Settings

KEY = "hardening-key"


@pytest.fixture(scope="module")
def small_photo(built_index: BuiltIndex) -> bytes:
    """A small crop of a collection photo: quick to index, still full of features."""
    image = Image.open(built_index.collection.images_dir / "coffee.jpg").convert("RGB")
    out = io.BytesIO()
    image.crop((100, 50, 340, 290)).save(out, "JPEG", quality=90)
    return out.getvalue()


def _client(index: str | Path, **settings: Any) -> TestClient:
    return TestClient(
        create_app(Settings(index=str(index), **settings)), raise_server_exceptions=False
    )


@pytest.fixture
def writable(index_copy: str) -> Iterator[TestClient]:
    with _client(index_copy) as client:
        yield client


def _warmed(timeout: float = 120.0) -> None:
    """Wait for the server's background warm-up (`readiness._warm`) to finish."""
    for thread in threading.enumerate():
        if thread.name == "viewfinder-warm":
            thread.join(timeout)
            assert not thread.is_alive(), "the warm-up did not finish"


def _error(response, status: int, code: str | None = None) -> dict[str, str]:  # noqa: ANN001
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert (
        set(error) == {"code", "message"} and error["message"] and "Traceback" not in response.text
    )
    assert code is None or error["code"] == code
    return error


def _add(client: TestClient, photo: bytes, **form: str):  # noqa: ANN202
    return client.post("/v1/images", files={"file": ("p.jpg", photo)}, data=form)


# -- stored input that a later read could not return --------------------------------------
HOSTILE_METADATA = [
    '{"x": "\\ud800"}',
    '{"a":' * 256 + "1" + "}" * 256,
    '{"a":' + "[" * 1000 + "]" * 1000 + "}",
    '{"n": ' + "9" * 4301 + "}",
    '{"v": NaN}',
    '{"v": Infinity}',
    '{"v": 1e400}',
    '{"k": 1, "k": 2}',
]


def test_hostile_metadata_is_refused_and_reads_stay_whole(
    writable: TestClient, small_photo: bytes
) -> None:
    for text in HOSTILE_METADATA:
        assert _error(_add(writable, small_photo, image_id="hostile", metadata=text), 422)[
            "message"
        ].startswith("metadata"), text
    assert writable.get("/v1/images", params={"limit": 500}).status_code == 200
    _error(writable.get("/v1/images/hostile"), 404)


json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**30), 10**30),
    st.floats(allow_nan=False),
    st.text(max_size=12),
)
metadata_objects = st.dictionaries(
    st.text(max_size=6),
    st.recursive(
        json_leaf,
        lambda inner: (
            st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3)
        ),
        max_leaves=8,
    ),
    max_size=4,
)


def test_accepted_metadata_reads_back_unchanged_everywhere(
    writable: TestClient, small_photo: bytes
) -> None:
    """Generated metadata: every one accepted is returned as sent by GET, the listing and search."""
    accepted: dict[str, Any] = {}

    @settings(
        max_examples=12,
        deadline=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )
    @given(metadata_objects)
    def add(metadata: dict[str, Any]) -> None:
        image_id = f"meta/{len(accepted)}"
        response = _add(writable, small_photo, image_id=image_id, metadata=json.dumps(metadata))
        assert response.status_code in (201, 422), response.text
        if response.status_code == 201:
            accepted[image_id] = metadata
            assert writable.get(f"/v1/images/{image_id}").json()["metadata"] == metadata

    add()
    assert accepted
    listed = {
        i["image_id"]: i["metadata"]
        for i in writable.get("/v1/images", params={"limit": 500}).json()["images"]
    }
    hits = writable.post(
        "/v1/search", params={"top_k": 100}, files={"file": ("q.jpg", small_photo)}
    ).json()["results"]
    found = {h["image_id"]: h["metadata"] for h in hits}
    for image_id, metadata in accepted.items():
        assert listed[image_id] == metadata and found[image_id] == metadata


# -- bounded parameters, ambiguous forms -------------------------------------------------------
@pytest.mark.parametrize(
    "path, name, bound",
    [
        ("/v1/images", "offset", MAX_OFFSET),
        ("/v1/images", "limit", MAX_LIMIT),
        ("/v1/search", "top_k", MAX_TOP_K),
        ("/v1/search", "min_inliers", MAX_MIN_INLIERS),
    ],
)
def test_every_integer_parameter_is_bounded(
    shared_index: str, path: str, name: str, bound: int
) -> None:
    with _client(shared_index, max_top_k=MAX_TOP_K) as client:
        for value in (bound + 1, 2**63, 10**40, -(2**63) - 1):
            send = (
                client.get
                if path == "/v1/images"
                else (lambda p, **kw: client.post(p, files={"file": ("q", b"x")}, **kw))
            )
            _error(send(path, params={name: value}), 422, "invalid_request")
        if path == "/v1/images":
            assert client.get(path, params={name: bound}).status_code == 200


def test_a_field_given_twice_is_ambiguous(shared_index: str, small_photo: bytes) -> None:
    with _client(shared_index) as client:
        for path in ("/v1/images", "/v1/search"):
            twice = client.post(
                path, files=[("file", ("a.jpg", small_photo)), ("file", ("b.jpg", small_photo))]
            )
            assert "file" in _error(twice, 422, "invalid_request")["message"]
        ids = client.post(
            "/v1/images", files={"file": ("a.jpg", small_photo)}, data={"image_id": ["a", "b"]}
        )
        assert "image_id" in _error(ids, 422)["message"]


# -- storage faults -----------------------------------------------------------------------------
def test_a_full_database_is_507_and_reads_go_on(
    writable: TestClient, small_photo: bytes, backend: str
) -> None:
    if backend != "sqlite":
        pytest.skip(
            "SQLite's page limit stands for a full disk; PostgreSQL's is in test_storage_faults"
        )
    engine = writable.app.state.gate.index().store.engine
    engine.dispose()
    event.listen(engine, "connect", lambda conn, _: conn.execute("PRAGMA max_page_count=1"))
    error = _error(_add(writable, small_photo, image_id="too-much"), 507, "insufficient_storage")
    assert "nothing was written" in error["message"]
    assert writable.post("/v1/search", files={"file": ("q.jpg", small_photo)}).status_code == 200
    assert writable.get("/v1/images").status_code == 200


def test_a_read_only_database_answers_503_and_still_searches(
    index_copy: str, backend: str, small_photo: bytes
) -> None:
    with _client(index_copy) as client:
        engine = client.app.state.gate.index().store.engine
        _warmed()  # the warm-up's connections opened before the database turns read-only
        engine.dispose()
        statement = (
            "PRAGMA query_only=ON"
            if backend == "sqlite"
            else "SET default_transaction_read_only = on"
        )

        def read_only(conn, _record) -> None:  # noqa: ANN001 — a DB-API connection
            conn.cursor().execute(statement)
            conn.commit()  # PostgreSQL: a SET rolled back with its transaction would be undone

        event.listen(engine, "connect", read_only)
        _error(_add(client, small_photo, image_id="x"), 503, "read_only")
        _error(client.delete("/v1/images/coffee.jpg"), 503, "read_only")
        assert (
            client.post("/v1/search", files={"file": ("q.jpg", small_photo)}).json()["results"][0][
                "image_id"
            ]
            == "coffee.jpg"
        )


def test_a_full_disk_is_507_until_space_is_freed(
    built_index: BuiltIndex, tmp_path: Path, small_photo: bytes
) -> None:
    with tmpfs(tmp_path / "disk", 20) as disk:
        index = Path(shutil.copy(built_index.path, disk / "index.sqlite"))
        with _client(index) as client:
            assert _add(client, small_photo, image_id="before").status_code == 201
            filler = fill(disk)
            _error(_add(client, small_photo, image_id="while-full"), 507, "insufficient_storage")
            assert (
                client.post("/v1/search", files={"file": ("q.jpg", small_photo)}).status_code == 200
            )
            filler.unlink()
            assert _add(client, small_photo, image_id="after").status_code == 201
            assert client.get("/v1/images/after").status_code == 200


def test_an_index_on_a_read_only_mount_is_served(
    built_index: BuiltIndex, tmp_path: Path, small_photo: bytes
) -> None:
    source = tmp_path / "src"
    source.mkdir()
    shutil.copy(built_index.path, source / "index.sqlite")
    (source / "index.sqlite").chmod(0o444)
    with (
        read_only_view(source, tmp_path / "view") as view,
        _client(view / "index.sqlite") as client,
    ):
        assert (
            client.post("/v1/search", files={"file": ("q.jpg", small_photo)}).json()["results"][0][
                "image_id"
            ]
            == "coffee.jpg"
        )
        assert client.get("/v1/images/coffee.jpg").status_code == 200
        _error(_add(client, small_photo, image_id="x"), 503, "read_only")


# -- security ------------------------------------------------------------------------------------
def test_keys_that_are_only_separators_are_refused_at_start_up() -> None:
    for keys in (" , ", ",", " ", ",,, ,"):
        with pytest.raises(ValidationError, match="holds no key"):
            Settings(index="x", api_keys=keys)
    assert Settings(index="x", api_keys=" a , b ").key_list == ("a", "b")


def test_cross_origin_writes_need_a_listed_origin(index_copy: str, small_photo: bytes) -> None:
    with _client(index_copy) as client:
        foreign = client.post(
            "/v1/images",
            files={"file": ("p.jpg", small_photo)},
            headers={"Origin": "http://evil.example"},
        )  # a page of another site
        _error(foreign, 403, "cross_origin_forbidden")
        _error(client.delete("/v1/images/coffee.jpg", headers={"Origin": "null"}), 403)
        own = client.post(
            "/v1/images",
            files={"file": ("p.jpg", small_photo)},
            headers={"Origin": "http://testserver"},
        )
        assert own.status_code == 201  # the service's own page
        assert _add(client, small_photo).status_code == 201  # no browser, no Origin
        search = client.post(
            "/v1/search",
            files={"file": ("q.jpg", small_photo)},
            headers={"Origin": "http://evil.example"},
        )
        assert search.status_code == 200 and "access-control-allow-origin" not in search.headers
    with _client(index_copy, cors_origins="https://app.example.org") as client:
        preflight = client.options(
            "/v1/images",
            headers={"Origin": "https://app.example.org", "Access-Control-Request-Method": "POST"},
        )
        assert preflight.status_code == 200
        assert preflight.headers["access-control-allow-origin"] == "https://app.example.org"
        allowed = client.post(
            "/v1/images",
            files={"file": ("p.jpg", small_photo)},
            headers={"Origin": "https://app.example.org"},
        )
        assert (
            allowed.status_code == 201
            and allowed.headers["access-control-allow-origin"] == "https://app.example.org"
        )
        _error(
            client.post(
                "/v1/images",
                files={"file": ("p.jpg", small_photo)},
                headers={"Origin": "https://other.example.org"},
            ),
            403,
        )
    with pytest.raises(ValidationError, match="not an origin"):
        Settings(index="x", cors_origins="app.example.org")


def test_pages_and_responses_carry_security_headers(shared_index: str) -> None:
    with _client(shared_index) as client:
        for path in ("/", "/docs", "/v1/stats", "/v1/images/nope"):
            response = client.get(path)
            assert response.headers["x-content-type-options"] == "nosniff"
            assert response.headers["referrer-policy"] == "no-referrer"
        for path in ("/", "/docs"):
            policy = client.get(path).headers["content-security-policy"]
            assert "default-src 'none'" in policy and "frame-ancestors 'none'" in policy
            assert "script-src" in policy and "http" not in policy
        docs = client.get("/docs").text
        assert "cdn." not in docs and "tiangolo" not in docs  # nothing from another site
        for asset, kind in (("swagger-ui-bundle.js", "javascript"), ("swagger-ui.css", "css")):
            served = client.get(f"/docs/{asset}")
            assert (
                served.status_code == 200
                and kind in served.headers["content-type"]
                and len(served.content) > 10_000
            )
            assert f"/docs/{asset}" in docs
        _error(client.get("/docs/../index.html"), 404)


def test_the_openapi_document_says_who_needs_a_key(shared_index: str) -> None:
    for overrides, secured in (
        ({}, set()),
        (
            {"api_keys": KEY},
            {
                ("/v1/images", "post"),
                ("/v1/images/{image_id}", "delete"),
                ("/v1/images/{image_id}", "patch"),
            },
        ),
        ({"api_keys": KEY, "public_search": False}, "all"),
    ):
        with _client(shared_index, **overrides) as client:
            document = client.get("/openapi.json").json()
            operations = {
                (path, method): op
                for path, ops in document["paths"].items()
                for method, op in ops.items()
            }
            api = {key for key in operations if key[0].startswith("/v1/")}
            expected = api if secured == "all" else secured
            assert {key for key, op in operations.items() if op.get("security")} == expected
            for key in api:
                assert {"422", "500", "503", "507"} <= set(operations[key]["responses"])
            for key in (("/v1/images", "post"), ("/v1/search", "post")):
                assert "400" in operations[key]["responses"]
            for path, ops in document[
                "paths"
            ].items():  # a 405 lists exactly the documented methods
                url = path.replace("{image_id}", "some/id")
                response = client.request("PUT", url)
                assert response.status_code in (401, 405), (url, response.text)
                if response.status_code == 405:
                    assert set(response.headers["allow"].split(", ")) == {m.upper() for m in ops}, (
                        url
                    )
