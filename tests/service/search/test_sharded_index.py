"""A sharded index answers as one index over the same images: the same hits with the same
scores, through adds, deletes and a collection-wide prepare."""

from __future__ import annotations

import itertools
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from demo_index import TEST_VOCABULARY, BuiltIndex, copy_index

from viewfinder.indexer.build import BuildOptions, build_folder
from viewfinder.service.search.edge_verification import EdgeOptions
from viewfinder.service.search.hubness import HubnessOptions
from viewfinder.service.search.metadata_filter import parse_filter
from viewfinder.service.search.query import SearchOptions, SearchResult
from viewfinder.service.search.scoring import Ranking
from viewfinder.service.search.sharded_index import ShardedIndex
from viewfinder.service.search.sharded_view import merge_rankings, shard_key, split_keys
from viewfinder.service.search.verification import VerificationOptions
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.index_store import IndexStoreError
from viewfinder.storage.shard_layout import init_layout, shard_of

#: Every stage a query can run: the vote, the fallback and expansion included.
OPTIONS = (
    SearchOptions(top_k=10),
    SearchOptions(top_k=10, expand=True),
    SearchOptions(top_k=10, verify="hough", verified_only=True),
    SearchOptions(top_k=10, verify="none"),
)


def _same(one: SearchResult, sharded: SearchResult) -> None:
    assert [h.image_id for h in sharded.hits] == [h.image_id for h in one.hits]
    np.testing.assert_allclose(
        [h.score for h in sharded.hits], [h.score for h in one.hits], rtol=0, atol=1e-6
    )
    assert [h.num_inliers for h in sharded.hits] == [h.num_inliers for h in one.hits]


def _compare(one: VisualIndex, sharded: ShardedIndex, built: BuiltIndex) -> int:
    """Search both with every query photo and every indexed image, under every option set;
    the number of searches compared."""
    compared = 0
    for options in OPTIONS:
        for path in sorted(built.collection.queries_dir.glob("*.jpg")):
            data = path.read_bytes()
            _same(one.search(data, options), sharded.search(data, options))
            compared += 1
        for image_id in sorted(one.live_image_ids())[:4]:
            a, b = one.search_indexed(image_id, options), sharded.search_indexed(image_id, options)
            assert a is not None and b is not None
            _same(a, b)
            compared += 1
    return compared


_names = itertools.count()


@pytest.fixture(params=["sqlite", "postgresql"])
def pair(request: pytest.FixtureRequest, built_index: BuiltIndex, tmp_path: Path):
    """The demo index, and a 3-shard index of the same images with its vocabulary: SQLite
    files, or PostgreSQL databases that creating the index creates on the server."""
    location = copy_index(built_index.path, tmp_path / "one")
    base, server = "shards", None
    if request.param == "postgresql":
        server = request.getfixturevalue("postgres_server")
        name = f"sharded_{os.getpid()}_{next(_names)}"
        base = server.url(name)
    layout = init_layout(tmp_path / "shards.toml", 3, base)
    try:
        yield from _pair(location, layout, built_index)
    finally:
        if server is not None:
            for i in range(3):
                server.drop_database(f"{name}_shard{i}")


def _pair(location: Path, layout, built_index: BuiltIndex):
    with VisualIndex.open(location) as one, ShardedIndex.create(layout.path) as sharded:
        sharded.set_vocabulary(one.require_tree(), one.settings)
        summary = build_folder(
            sharded,
            built_index.collection.images_dir,
            BuildOptions(workers=1, vocabulary=TEST_VOCABULARY),
            progress=False,
        )
        assert summary.indexed == len(one.live_image_ids()) and not summary.failed
        yield one, sharded


def test_every_shard_holds_part_and_each_image_is_on_its_hashed_shard(pair) -> None:
    one, sharded = pair
    counts = [len(s.live_image_ids()) for s in sharded.shards]
    assert sum(counts) == len(one.live_image_ids()) and min(counts) > 0
    for i, index in enumerate(sharded.shards):
        assert all(shard_of(image_id, 3) == i for image_id in index.live_image_ids())


def test_a_sharded_index_answers_as_one_index(pair, built_index: BuiltIndex) -> None:
    one, sharded = pair
    assert not sharded.needs_prepare()
    assert _compare(one, sharded, built_index) > 40


def test_equal_after_adds_deletes_and_a_collection_wide_prepare(
    pair, built_index: BuiltIndex
) -> None:
    one, sharded = pair
    queries = sorted(built_index.collection.queries_dir.glob("*.jpg"))[:6]
    for path in queries:
        for index in (one, sharded):
            index.add(f"added/{path.name}", path.read_bytes(), {"added": True})
    for image_id in sorted(one.live_image_ids())[:2]:
        assert one.delete(image_id) and sharded.delete(image_id)
    assert sharded.needs_prepare()
    _compare(one, sharded, built_index)  # the weighting of the last prepare, on both
    whole = HubnessOptions(max_fraction=1.0, min_sample=1)  # the small collection: all of it
    one.prepare(hubness=whole)
    summary = sharded.prepare(hubness=whole)
    assert summary.num_images == len(one.live_image_ids())
    assert not sharded.needs_prepare()
    weightings = [s.store.stored_weighting() for s in sharded.shards]
    assert {w.num_images for w in weightings} == {summary.num_images}
    # Hubness is surveyed over the whole collection: each image's factor is one index's.
    one_factors = one.store.stored_weighting().hub_factors
    for shard, weighting in zip(sharded.shards, weightings, strict=True):
        for image_id in shard.live_image_ids():
            expected = one_factors[one.get(image_id).pk]
            assert weighting.hub_factors[shard.get(image_id).pk] == pytest.approx(expected)
    assert (one_factors > 1).any()
    _compare(one, sharded, built_index)
    added = parse_filter(["added:true"])
    data = queries[0].read_bytes()
    filtered = SearchOptions(top_k=10, metadata_filter=added)
    _same(one.search(data, filtered), sharded.search(data, filtered))


def test_edge_verification_answers_as_one_index(pair, built_index: BuiltIndex) -> None:
    """The shards check their own candidates' edges: with every keypoint bar out of reach
    (rescue) or every verified hit to confirm, the hits, how each is verified and their
    poses are one index's."""
    one, sharded = pair
    rescue = SearchOptions(top_k=5, verification=VerificationOptions(min_inliers=10_000))
    confirm = SearchOptions(top_k=5, chamfer="all", edges=EdgeOptions(confirm_below=10_000))
    by_edges = 0
    for options in (rescue, confirm, replace(rescue, expand=True)):
        for path in sorted(built_index.collection.queries_dir.glob("*.jpg"))[:5]:
            a, b = (
                one.search(path.read_bytes(), options),
                sharded.search(path.read_bytes(), options),
            )
            _same(a, b)
            assert [h.verified_by for h in b.hits] == [h.verified_by for h in a.hits]
            for x, y in zip(a.hits, b.hits, strict=True):
                assert (x.query_from_db is None) == (y.query_from_db is None)
                if x.query_from_db is not None:
                    np.testing.assert_allclose(y.query_from_db, x.query_from_db, atol=1e-9)
            by_edges += sum(h.verified_by in ("edges", "both") for h in a.hits)
    assert by_edges >= 10


def _same_matches(one: SearchResult, sharded: SearchResult) -> int:
    """The hits' matches are equal on both (None on the same hits); the verified hits."""
    _same(one, sharded)
    for a, b in zip(one.hits, sharded.hits, strict=True):
        assert (a.matches is None) == (b.matches is None) == (not a.verified)
        if a.matches is not None:
            np.testing.assert_array_equal(b.matches, a.matches)
    return sum(h.verified for h in one.hits)


def test_the_shards_send_back_the_matches_one_index_finds(pair, built_index: BuiltIndex) -> None:
    one, sharded = pair
    verified = 0
    for options in (
        SearchOptions(top_k=5, return_matches=True),
        SearchOptions(top_k=5, verify="hough", expand=True, return_matches=True),
    ):
        for path in sorted(built_index.collection.queries_dir.glob("*.jpg"))[:4]:
            data = path.read_bytes()
            verified += _same_matches(one.search(data, options), sharded.search(data, options))
        image_id = sorted(one.live_image_ids())[0]
        a = one.search_indexed(image_id, options, exclude_self=False)
        b = sharded.search_indexed(image_id, options, exclude_self=False)
        assert a is not None and b is not None
        verified += _same_matches(a, b)
    assert verified >= 10


def test_writes_go_to_the_owning_shard_and_pages_cover_every_shard(pair) -> None:
    one, sharded = pair
    ids = sorted(one.live_image_ids())
    records, total = sharded.page(0, 100)
    assert total == len(ids) and sorted(r.image_id for r in records) == ids
    first, _ = sharded.page(0, 3)
    rest, _ = sharded.page(3, 100)
    assert [r.image_id for r in first + rest] == [r.image_id for r in records]
    shards = [sharded.layout.shard_of(r.image_id) for r in records]
    assert shards == sorted(shards)  # by shard, then as each shard's were added
    for offset in range(len(ids) + 1):
        assert [r.image_id for r in sharded.page(offset, 2)[0]] == [
            r.image_id for r in records[offset : offset + 2]
        ]
    record = sharded.update_metadata(ids[0], {"k": 1})
    assert record is not None and record.metadata == {"k": 1}
    assert sharded.shard_for(ids[0]).get(ids[0]).metadata == {"k": 1}
    assert sharded.thumbnail(ids[0]) == one.thumbnail(ids[0])
    assert sharded.stats()["images"] == len(ids) and len(sharded.stats()["shards"]) == 3


def test_shards_with_different_vocabularies_are_refused(built_index, tmp_path: Path) -> None:
    layout = init_layout(tmp_path / "shards.toml", 2, "shards")
    with ShardedIndex.create(layout.path):
        pass
    location = copy_index(built_index.path, tmp_path / "other")
    with VisualIndex.open(location) as other:
        tree, settings = other.require_tree(), other.settings
    with VisualIndex.create(layout.shards[0].location) as s0:
        s0.set_vocabulary(tree, settings)
    with VisualIndex.create(layout.shards[1].location) as s1:
        s1.set_vocabulary(replace(tree, centers=tree.centers + 1.0), settings)
    with pytest.raises(IndexStoreError, match="different vocabularies"):
        ShardedIndex.open(layout.path)


def test_keys_name_the_shard_and_the_merge_orders_by_score_then_key() -> None:
    assert split_keys([shard_key(5, 2, 3), shard_key(7, 0, 3), shard_key(1, 2, 3)], 3) == {
        2: [5, 1],
        0: [7],
    }
    rankings = [
        Ranking(np.array([4, 9]), np.array([0.9, 0.5]), 10),
        Ranking(np.array([2]), np.array([0.5]), 5),
    ]
    merged = merge_rankings(rankings, 2)
    assert merged.pks.tolist() == [shard_key(4, 0, 2), shard_key(2, 1, 2)]  # 5 < 18
    assert merged.scores.tolist() == [0.9, 0.5] and merged.num_postings == 15
