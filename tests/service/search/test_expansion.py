"""Query expansion: which features of a verified hit join the query, which hits expand it,
ranking with indexed features, and `SearchOptions.expand` end to end on the demo index."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from demo_index import BuiltIndex, copy_index, described_afresh

from viewfinder.indexer.keypoint_geometry import geometry_codes
from viewfinder.service.search.expansion import ExpansionOptions, expansion_hits, features_in_view
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.query_terms import IndexedFeatures
from viewfinder.service.search.ranking import RankingQuery, rank
from viewfinder.service.search.visual_index import VisualIndex


def test_features_in_view_keeps_what_the_transform_maps_inside_the_query() -> None:
    keypoints = np.array(
        [[10, 10, 1, 0], [90, 50, 1, 0], [150, 20, 1, 0], [50, 120, 1, 0]], np.float32
    )
    whole = (0.0, 0.0, 100.0, 100.0)
    assert features_in_view(keypoints, np.eye(3), whole).tolist() == [0, 1]
    shift = np.array([[1, 0, -60], [0, 1, 0], [0, 0, 1]], np.float64)  # db x − 60 = query x
    assert features_in_view(keypoints, shift, whole).tolist() == [1, 2]
    assert features_in_view(keypoints, np.eye(3), whole, margin=0.25).tolist() == [0, 1, 3]
    # A region of the query: only what falls in it.
    assert features_in_view(keypoints, np.eye(3), (50.0, 0.0, 200.0, 60.0)).tolist() == [1, 2]
    # A point the homography sends to infinity is not in view.
    vanishing = np.array([[1, 0, 0], [0, 1, 0], [-0.01, 0, 1]], np.float64)
    assert features_in_view(np.array([[100, 5, 1, 0]], np.float32), vanishing, whole).size == 0
    assert features_in_view(np.zeros((0, 4), np.float32), np.eye(3), whole).size == 0


def test_expansion_hits_are_the_verified_candidates_with_most_inliers() -> None:
    inliers = np.array([5, 40, 12, 40, 90, 0])
    assert expansion_hits(inliers, 12, 3).tolist() == [4, 1, 3]  # ties in candidate order
    assert expansion_hits(inliers, 12, 10).tolist() == [4, 1, 3, 2]
    assert expansion_hits(inliers, 100, 10).size == 0


def test_expansion_options_are_checked() -> None:
    with pytest.raises(ValueError, match="hits"):
        ExpansionOptions(hits=0)
    with pytest.raises(ValueError, match="margin"):
        ExpansionOptions(margin=-0.1)


def test_indexed_features_rank_as_the_same_features_uploaded(built_index: BuiltIndex) -> None:
    """A subset of an indexed image's features, signatures and angle and scale codes read
    from its postings, scores every image exactly as the same features computed from the
    photo (weak geometric consistency included, the default)."""
    with VisualIndex.open(built_index.path) as index:
        record, words, signatures = described_afresh(index, built_index, "coins.jpg")
        photo = (built_index.collection.images_dir / "coins.jpg").read_bytes()
        geometry = geometry_codes(index.extract(photo).keypoints)
        keep = np.arange(0, words.size, 3)  # every third feature: a word's features are split
        with index.store.read() as reader:
            snapshot = index._snapshot_for(reader)
            stored_words = reader.keypoints([record.pk])[record.pk][1]
            uploaded = rank(
                reader,
                snapshot,
                RankingQuery(words[keep], signatures[keep], (), geometry[keep]),
                20,
                index.weighting,
            )
            indexed = rank(
                reader,
                snapshot,
                RankingQuery(
                    np.zeros(0, np.int32), None, [IndexedFeatures(record.pk, stored_words, keep)]
                ),
                20,
                index.weighting,
            )
            both = rank(
                reader,
                snapshot,
                RankingQuery(
                    words[keep],
                    signatures[keep],
                    [IndexedFeatures(record.pk, stored_words, keep)],
                    geometry[keep],
                ),
                20,
                index.weighting,
            )
    assert np.array_equal(stored_words, words)
    assert uploaded.pks.tolist() == indexed.pks.tolist() and np.allclose(
        uploaded.scores, indexed.scores
    )
    # Twice the same features: every vote doubles, as does the query's norm.
    assert both.pks.tolist() == uploaded.pks.tolist()
    assert both.num_postings == uploaded.num_postings


@pytest.fixture
def index_with_copy(built_index: BuiltIndex, tmp_path: Path) -> Path:
    """The demo index plus the warped copy of coins.jpg."""
    path = copy_index(built_index.path, tmp_path / "index")
    query = next(q for q in built_index.collection.queries if q.image_id == "coins.jpg")
    with VisualIndex.open(path) as index:
        index.add("copy-of-coins", query.path.read_bytes())
    return path


def test_expand_keeps_every_verified_hit_and_times_the_expansion(
    index_with_copy: Path, built_index: BuiltIndex
) -> None:
    photo = (built_index.collection.images_dir / "coins.jpg").read_bytes()
    options = SearchOptions(top_k=10)
    with VisualIndex.open(index_with_copy) as index:
        plain = index.search(photo, options)
        expanded = index.search(photo, replace(options, expand=True))
        unverified = index.search(photo, replace(options, expand=True, verify="none"))
        by_image = index.search_indexed("coins.jpg", replace(options, expand=True))
    verified = {h.image_id for h in plain.hits if h.verified}
    assert {"coins.jpg", "copy-of-coins"} <= verified
    assert verified <= {h.image_id for h in expanded.hits if h.verified}
    assert "expand" in expanded.timing_ms and "expand" not in plain.timing_ms
    assert expanded.hits[0].image_id == plain.hits[0].image_id == "coins.jpg"
    assert "expand" not in unverified.timing_ms  # nothing verified: nothing to expand with
    assert by_image is not None and "coins.jpg" not in [h.image_id for h in by_image.hits]
    assert {h.image_id for h in by_image.hits if h.verified} >= verified - {"coins.jpg"}


def test_multiple_assignment_ranks_with_the_extra_words(built_index: BuiltIndex) -> None:
    photo = (built_index.collection.images_dir / "coins.jpg").read_bytes()
    with VisualIndex.open(built_index.path) as index:
        plain = index.search(
            photo,
            SearchOptions(
                top_k=5,
                verify="none",
                scoring=replace(SearchOptions().scoring, multiple_assignment=1),
            ),
        )
        assigned = index.search(
            photo,
            SearchOptions(
                top_k=5,
                verify="none",
                scoring=replace(
                    SearchOptions().scoring, multiple_assignment=3, assignment_ratio=2.0
                ),
            ),
        )
    assert plain.hits[0].image_id == assigned.hits[0].image_id == "coins.jpg"
    # Its scores are not the plain ones: the extra words voted.
    assert [h.bow_score for h in assigned.hits] != [h.bow_score for h in plain.hits]
