"""Two `viewfinder serve` processes on one index, as replicas behind a load balancer: what
one acknowledges, the other shows at its next request (search, fetch by id, list)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack

import httpx
from demo_index import BuiltIndex
from live_server import running_server


def _search_ids(client: httpx.Client, data: bytes, **params: str | int) -> list[str]:
    response = client.post("/v1/search", params=params, files={"file": ("q.jpg", data)})
    assert response.status_code == 200, response.text
    return [hit["image_id"] for hit in response.json()["results"]]


def _listed_ids(client: httpx.Client) -> set[str]:
    response = client.get("/v1/images", params={"limit": 500})
    assert response.status_code == 200, response.text
    page = response.json()
    assert page["total"] == len(page["images"])  # one page holds the small test index
    return {image["image_id"] for image in page["images"]}


def test_replicas_see_each_others_writes(index_copy: str, built_index: BuiltIndex) -> None:
    queries = {q.image_id: q for q in built_index.collection.queries}
    rocket = queries["rocket.jpg"].path.read_bytes()
    coins = queries["coins.jpg"].path.read_bytes()
    with ExitStack() as stack:
        a, b = (stack.enter_context(running_server(index_copy)) for _ in range(2))
        ca, cb = stack.enter_context(a.client()), stack.enter_context(b.client())
        # Both replicas have scored a query, so each holds a snapshot that the other's
        # writes make stale.
        assert _search_ids(ca, rocket)[0] == _search_ids(cb, rocket)[0] == "rocket.jpg"
        before = _listed_ids(cb)

        added = ca.post(
            "/v1/images", files={"file": ("r.jpg", rocket)}, data={"image_id": "replica/rocket"}
        )
        assert added.status_code == 201, added.text
        assert "replica/rocket" in _search_ids(cb, rocket)[:2]
        assert cb.get("/v1/images/replica/rocket").status_code == 200
        assert _listed_ids(cb) == before | {"replica/rocket"}

        assert cb.delete("/v1/images/replica/rocket").status_code == 204
        for verify in ("none", "ransac"):
            assert "replica/rocket" not in _search_ids(ca, rocket, top_k=100, verify=verify)
        assert ca.get("/v1/images/replica/rocket").status_code == 404
        assert _listed_ids(ca) == before

        # Concurrent adds on both replicas: every one acknowledged, none lost.
        def add(job: tuple[httpx.Client, str, bytes]) -> int:
            client, image_id, data = job
            return client.post(
                "/v1/images", files={"file": ("p.jpg", data)}, data={"image_id": image_id}
            ).status_code

        jobs = [
            (client, f"{name}/{photo}/{i}", data)
            for i in range(3)
            for name, client in (("a", ca), ("b", cb))
            for photo, data in (("rocket", rocket), ("coins", coins))
        ]
        with ThreadPoolExecutor(4) as pool:
            assert list(pool.map(add, jobs)) == [201] * len(jobs)
        # One id added on both at once: one add creates it, the other replaces it.
        with ThreadPoolExecutor(2) as pool:
            both = list(
                pool.map(
                    lambda c: c.post(
                        "/v1/images",
                        files={"file": ("c.jpg", coins)},
                        data={"image_id": "both/coins"},
                    ),
                    (ca, cb),
                )
            )
        assert sorted((r.status_code, r.json()["replaced"]) for r in both) == [
            (200, True),
            (201, False),
        ]
        added_ids = {image_id for _, image_id, _ in jobs} | {"both/coins"}
        for client in (ca, cb):
            assert _listed_ids(client) == before | added_ids
            assert client.get("/v1/stats").json()["images"] == len(before) + len(added_ids)
            assert {f"{name}/coins/{i}" for name in "ab" for i in range(3)} <= set(
                _search_ids(client, coins, top_k=20)
            )
        assert "Traceback" not in a.output() + b.output()
