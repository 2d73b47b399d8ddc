"""Shards served by Dask actors on a real `LocalCluster`: the same answers as the shards
opened in this process, writes routed to their shard's worker, and a shard whose worker is
killed left out of searches (named) until it is placed again, with every acknowledged write
still there."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from demo_index import TEST_VOCABULARY, BuiltIndex

from viewfinder.indexer.build import BuildOptions, build_folder
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.sharded_index import ShardedIndex, ShardServing
from viewfinder.service.search.sharded_view import ShardUnavailable
from viewfinder.service.search.verification import VerificationOptions
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.shard_layout import init_layout


@pytest.fixture(scope="module")
def layout(built_index: BuiltIndex, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2-shard index of the demo images, with the demo index's vocabulary."""
    folder = tmp_path_factory.mktemp("cluster")
    written = init_layout(folder / "shards.toml", 2, "shards")
    with VisualIndex.open(built_index.path) as one, ShardedIndex.create(written.path) as sharded:
        sharded.set_vocabulary(one.require_tree(), one.settings)
        build_folder(
            sharded,
            built_index.collection.images_dir,
            BuildOptions(workers=1, vocabulary=TEST_VOCABULARY),
            progress=False,
        )
    return written.path


def _answer(result) -> list[tuple[str, float, int]]:
    return [(h.image_id, round(h.score, 9), h.num_inliers) for h in result.hits]


def test_actors_answer_as_the_shards_in_this_process(layout: Path, built_index) -> None:
    queries = sorted(built_index.collection.queries_dir.glob("*.jpg"))[:4]
    with (
        ShardedIndex.open(layout) as local,
        ShardedIndex.open(layout, serving=ShardServing("local:2", 60)) as served,
    ):
        for path in queries:
            data = path.read_bytes()
            for options in (SearchOptions(), SearchOptions(expand=True, verify="hough")):
                a, b = local.search(data, options), served.search(data, options)
                assert _answer(b) == _answer(a) and not b.missing_shards
        image_id = sorted(local.live_image_ids())[0]
        assert _answer(served.search_indexed(image_id)) == _answer(local.search_indexed(image_id))
        # The actors check their candidates' edges too: every keypoint bar out of reach, the
        # hits are verified by their edges alone, as on the shards in this process.
        rescue = SearchOptions(verification=VerificationOptions(min_inliers=10_000))
        a, b = (
            local.search(queries[0].read_bytes(), rescue),
            served.search(queries[0].read_bytes(), rescue),
        )
        assert _answer(b) == _answer(a) and b.hits[0].verified_by == "edges"
        assert [h.verified_by for h in b.hits] == [h.verified_by for h in a.hits]
        np.testing.assert_array_equal(b.hits[0].query_from_db, a.hits[0].query_from_db)
        # The actors verify their candidates: the matches come back with the verifications.
        asked = SearchOptions(return_matches=True)
        a, b = (
            local.search(queries[0].read_bytes(), asked),
            served.search(queries[0].read_bytes(), asked),
        )
        assert b.hits[0].verified and b.hits[0].matches is not None
        for x, y in zip(a.hits, b.hits, strict=True):
            assert (x.matches is None) == (y.matches is None)
            if x.matches is not None:
                np.testing.assert_array_equal(y.matches, x.matches)
        added = served.add("added/one.jpg", queries[0].read_bytes(), {"k": "v"})
        assert not added.replaced
        assert served.get("added/one.jpg").metadata == {"k": "v"}
        assert served.stats()["images"] == local.stats()["images"]
        assert served.delete("added/one.jpg") and local.get("added/one.jpg") is None


def test_a_killed_shard_is_left_out_then_back_with_its_writes(layout: Path, built_index) -> None:
    query = sorted(built_index.collection.queries_dir.glob("*.jpg"))[0].read_bytes()
    with ShardedIndex.open(layout, serving=ShardServing("local:2", 20)) as served:
        full = served.search(query, SearchOptions(top_k=20))
        target = served.shards[0]
        kept = "kept/acknowledged.jpg"
        while served.layout.shard_of(kept) != 0:  # an id of the shard to be killed
            kept = "kept/" + kept
        served.add(kept, query)
        address = target._actor._address
        pid = served._cluster.client.run(os.getpid, workers=[address])[address]
        os.kill(pid, signal.SIGKILL)
        partial = served.search(query, SearchOptions(top_k=20))
        assert partial.missing_shards == (target.name,)
        on_other = {h.image_id for h in partial.hits}
        assert on_other and all(served.layout.shard_of(i) == 1 for i in on_other)
        served.partial_results = False
        deadline = time.monotonic() + 90
        while True:  # the shard is placed again on a live worker
            try:
                again = served.search(query, SearchOptions(top_k=20))
                break
            except ShardUnavailable:
                assert time.monotonic() < deadline, "the shard never came back"
        assert not again.missing_shards
        assert served.get(kept) is not None  # acknowledged before the kill: still there
        ids = [h.image_id for h in again.hits if h.image_id != kept]
        assert ids == [h.image_id for h in full.hits][: len(ids)]
        assert served.delete(kept)
