"""Two `VisualIndex` instances on one index (each with its own engine, as two server
processes have): each one's queries follow the other's writes, and whether an add
replaced an image is decided by the write itself."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

from demo_index import BuiltIndex

from viewfinder.service.search.query import SearchOptions, SearchResult
from viewfinder.service.search.visual_index import AddOutcome, VisualIndex
from viewfinder.storage.catalogue import NewImage


def _ids(result: SearchResult) -> list[str]:
    return [hit.image_id for hit in result.hits]


def test_each_instance_follows_the_others_writes_and_prepare(
    index_copy: str, built_index: BuiltIndex
) -> None:
    query = next(
        q for q in built_index.collection.queries if q.image_id == "moon.jpg"
    ).path.read_bytes()
    photo = (built_index.collection.images_dir / "moon.jpg").read_bytes()
    wide = SearchOptions(top_k=20, verify="none")
    with VisualIndex.open(index_copy) as a, VisualIndex.open(index_copy) as b:
        assert (
            _ids(b.search(query))[0] == "moon.jpg"
        )  # b now holds a snapshot a's writes make stale
        assert not a.add("copy/moon", photo).replaced
        assert "copy/moon" in _ids(b.search(query))[:2] and b.get("copy/moon") is not None
        assert b.add("copy/moon", photo).replaced and a.add("copy/moon", photo).replaced
        assert _ids(b.search(query, wide)).count("copy/moon") == 1  # the replaced ones are gone
        assert b.delete("copy/moon")
        a.prepare()  # a new weighting and a purge: b must reload everything, not catch up
        assert "copy/moon" not in _ids(b.search(query, wide)) and b.get("copy/moon") is None
        with VisualIndex.open(index_copy) as fresh:
            expected = fresh.search(query, wide)
        caught_up = b.search(query, wide)
        assert _ids(caught_up) == _ids(expected)
        assert [h.score for h in caught_up.hits] == [h.score for h in expected.hits]
        assert b.stats() == a.stats()


def test_adds_of_one_id_at_once_in_two_instances_replace_in_turn(
    index_copy: str, built_index: BuiltIndex
) -> None:
    photo = (built_index.collection.images_dir / "coins.jpg").read_bytes()
    with VisualIndex.open(index_copy) as a, VisualIndex.open(index_copy) as b:
        for round_ in range(3):
            image_id = f"race/{round_}"
            entries = [(index, index.prepare_entry(image_id, photo)) for index in (a, b)]
            start = threading.Barrier(2)

            def add(
                job: tuple[VisualIndex, NewImage], start: threading.Barrier = start
            ) -> AddOutcome:
                start.wait()
                return job[0].add_entry(job[1])

            with ThreadPoolExecutor(2) as pool:
                outcomes = list(pool.map(add, entries))
            # The writes are serialised by the database: the first adds, the second replaces.
            assert sorted(o.replaced for o in outcomes) == [False, True]
            assert a.get(image_id) is not None and b.live_image_ids() == a.live_image_ids()
