"""Searches that rank from the inverted file held in memory answer exactly as those that
read it from the database: at first, after adds and deletes (caught up by segment), after
a `prepare` (loaded again), and for a read transaction older than the newest copy."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
from demo_index import BuiltIndex, copy_index

from viewfinder.indexer.decode import DecodeOptions
from viewfinder.service.search import visual_index
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.visual_index import VisualIndex

OPTIONS = (SearchOptions(top_k=10), SearchOptions(top_k=10, expand=True))


def _answers(index: VisualIndex, queries: list[bytes]) -> list[list[tuple[str, float, int]]]:
    return [
        [(h.image_id, h.score, h.num_inliers) for h in index.search(q, o).hits]
        for q in queries
        for o in OPTIONS
    ]


@pytest.fixture
def indexes(built_index: BuiltIndex, tmp_path: Path):
    location = copy_index(built_index.path, tmp_path / "index")
    with (
        VisualIndex.open(location, resident_postings=False) as database,
        VisualIndex.open(location, resident_postings=True) as memory,
    ):
        yield database, memory


def test_ranking_from_memory_is_ranking_from_the_database(indexes, built_index) -> None:
    database, memory = indexes
    queries = [p.read_bytes() for p in sorted(built_index.collection.queries_dir.glob("*.jpg"))]
    assert not database.resident_postings and memory.resident_postings
    assert _answers(memory, queries) == _answers(database, queries)
    first = memory._postings_history[-1]
    held = memory._features
    assert held is not None and len(held) == len(database.live_image_ids())
    for i, path in enumerate(sorted(built_index.collection.queries_dir.glob("*.jpg"))[:3]):
        database.add(f"added/{i}.jpg", path.read_bytes())
    database.delete(sorted(database.live_image_ids())[0])
    assert _answers(memory, queries) == _answers(database, queries)
    caught_up = memory._postings_history[-1]
    assert caught_up.epoch == first.epoch and caught_up.parts[0] is first.parts[0]
    assert memory._features is held  # the images added since are read through
    database.prepare()
    assert _answers(memory, queries) == _answers(database, queries)
    assert memory._postings_history[-1].epoch != first.epoch
    assert memory._features is not held  # loaded again: the purged images let go
    assert len(memory._features) == len(database.live_image_ids())
    assert len(memory._postings_history) == 1  # the copies before the prepare let go


def test_an_older_transaction_uses_its_own_copy_or_the_database(indexes, built_index) -> None:
    database, memory = indexes
    photo = next(iter(sorted(built_index.collection.queries_dir.glob("*.jpg")))).read_bytes()
    memory.warm()
    with memory.store.read() as old:
        before = old.generation()  # the transaction's snapshot starts at its first read
        database.add("added/new.jpg", photo)
        memory.warm()  # a newer state, published
        held = memory._postings_for(old)
        assert held is not None and held.generation == before == old.generation()
        assert memory._postings_history[-1].generation > before
        memory._postings_history.popleft()  # that copy no longer held
        assert memory._postings_for(old) is None  # then it reads the database


def test_an_inverted_file_too_large_for_the_memory_left_is_read_from_the_database(
    indexes, built_index, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """Asked to hold its postings in memory with almost none available, an index says so
    once and reads the database instead, with the same answers, rather than being killed."""
    database, memory = indexes
    monkeypatch.setattr(visual_index, "available_memory", lambda: 1000)
    queries = [p.read_bytes() for p in sorted(built_index.collection.queries_dir.glob("*.jpg"))]
    with caplog.at_level(logging.WARNING, logger="viewfinder.service"):
        assert _answers(memory, queries) == _answers(database, queries)
    assert not memory.resident_postings and not memory._postings_history
    assert sum("memory available" in r.getMessage() for r in caplog.records) == 1


def test_warming_searches_once_by_the_first_image_and_once_with_its_thumbnail(
    indexes, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """`warm` primes the search path (the compiled kernels, the libraries) with two real
    searches, and a failure of those is logged, never raised: the load itself worked."""
    _, memory = indexes
    first = memory.page(0, 1)[0][0].image_id
    calls: list[tuple[str, object]] = []
    search_indexed, search = memory.search_indexed, memory.search
    monkeypatch.setattr(
        memory, "search_indexed", lambda i, o: calls.append(("indexed", i)) or search_indexed(i, o)
    )
    monkeypatch.setattr(memory, "search", lambda d, o: calls.append(("upload", d)) or search(d, o))
    memory.warm()
    assert calls == [("indexed", first), ("upload", memory.thumbnail(first))]
    assert memory._postings_history  # and the inverted file is loaded

    def broken(*_: object) -> None:
        raise RuntimeError("no search today")

    monkeypatch.setattr(memory, "search_indexed", broken)
    with caplog.at_level(logging.WARNING, logger="viewfinder.service"):
        memory.warm()
    assert any("warm-up search" in r.getMessage() for r in caplog.records)


def test_a_thumbnail_the_input_limits_refuse_primes_nothing_more_and_logs_nothing(
    built_index, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """An index served with input limits its thumbnails fail (here a least side of 10 000
    px) warms without the upload search, and without a warning at every start."""
    location = copy_index(built_index.path, tmp_path / "strict")
    strict = DecodeOptions(min_side=10_000)
    with VisualIndex.open(location, strict, resident_postings=True) as index:
        with caplog.at_level(logging.WARNING, logger="viewfinder.service"):
            index.warm()
        assert index._postings_history
    assert not [r for r in caplog.records if "warm-up search" in r.getMessage()]


def test_keypoints_and_codes_too_large_for_the_memory_left_are_kept_for_the_images_searched(
    indexes, built_index, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """With room for the inverted file but not for every image's keypoints and codes, an
    index says so once, holds the postings, and keeps the keypoints and codes of the images
    its searches verify, within its share of the memory: the same answers."""
    database, memory = indexes
    features = database.stats()["features"]
    monkeypatch.setattr(visual_index, "available_memory", lambda: 36 * features)
    queries = [p.read_bytes() for p in sorted(built_index.collection.queries_dir.glob("*.jpg"))]
    with caplog.at_level(logging.WARNING, logger="viewfinder.service"):
        assert _answers(memory, queries) == _answers(database, queries)
    assert memory.resident_postings and memory._postings_history
    held = memory._features
    assert held is not None and 0 < len(held) < len(database.live_image_ids())
    assert held.nbytes <= visual_index.RESIDENT_MEMORY_SHARE * 36 * features
    assert sum("only those of the images searched" in r.getMessage() for r in caplog.records) == 1
