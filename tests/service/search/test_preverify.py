"""The vote before full verification: a long candidate list, each candidate's weakly
consistent matches counted from the ranking's votes, only those with enough verified."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from demo_index import BuiltIndex

from viewfinder.service.search.preverify import PreverifyOptions, passes_vote, unsure
from viewfinder.service.search.query import Query, SearchOptions
from viewfinder.service.search.scoring import ScoringOptions
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.service.search.weak_geometry import GeometricVotes, WeakGeometryOptions

WGC = ScoringOptions(weak_geometry=True)
#: The demo photos share many features: the bar is set above what their unrelated images get.
VOTES = 120


def test_the_rule_is_a_threshold_on_consistent_votes() -> None:
    counts = np.array([0, 4, 5, 30, 2, 9])
    np.testing.assert_array_equal(
        passes_vote(counts, PreverifyOptions(candidates=10, head=0, min_votes=5)),
        [0, 0, 1, 1, 0, 1],
    )
    np.testing.assert_array_equal(
        passes_vote(counts, PreverifyOptions(candidates=10, head=2, min_votes=5, head_votes=0)),
        [1, 1, 1, 1, 0, 1],
    )
    # The head needs `head_votes`: of the first five, those with fewer are not verified.
    np.testing.assert_array_equal(
        passes_vote(counts, PreverifyOptions(candidates=10, head=5, min_votes=5, head_votes=3)),
        [0, 1, 1, 1, 0, 1],
    )
    with pytest.raises(ValueError):
        PreverifyOptions(min_votes=-1)
    with pytest.raises(ValueError):
        PreverifyOptions(head_votes=-1)
    with pytest.raises(ValueError):
        PreverifyOptions(fallback=-1)


def test_the_ranking_is_unsure_when_no_candidate_reaches_the_inlier_bar() -> None:
    assert unsure(np.array([0, 11, 3]), 12)
    assert unsure(np.zeros(0, np.int64), 12)
    assert not unsure(np.array([0, 12, 3]), 12)


def _codes(angle_bin: np.ndarray, scale_bin: np.ndarray, options: WeakGeometryOptions):
    """Query codes whose votes against database codes `(0 << 8) | 128` fall in the given
    bins."""
    turn = np.asarray(angle_bin) * (256 // options.angle_bins)
    ratio = (np.asarray(scale_bin) - options.half_scale_bins) * options.scale_step
    return (turn << 8 | (128 + ratio)).astype(np.uint16), np.full(turn.size, 128, np.uint16)


def test_consistent_counts_count_each_candidates_agreeing_votes() -> None:
    options = WeakGeometryOptions(angle_bins=8, peak_width=1)
    pks = np.array([7, 7, 7, 7, 3, 3, 9])
    query, db = _codes([1, 1, 1, 5, 2, 6, 0], [4, 4, 4, 4, 1, 1, 2], options)
    votes = GeometricVotes(pks, np.full(7, 0.5), query, db, options)
    # pk 7: 3 agree on angle 1 (4 on scale 4) → 3; pk 3: angles split → 1; 12 has none.
    np.testing.assert_array_equal(votes.counts_of(np.array([3, 7, 12])), [1, 3, 0])
    np.testing.assert_allclose(votes.scores_of(np.array([3, 7, 12])), [0.5, 1.5, 0.0])


def test_the_vote_verifies_only_candidates_with_enough_consistent_matches(
    built_index: BuiltIndex,
) -> None:
    collection = built_index.collection
    with VisualIndex.open(built_index.path) as index:
        count = index.store.count_images()
        options = SearchOptions(
            scoring=WGC, preverify=PreverifyOptions(candidates=count, head=0, min_votes=VOTES)
        )
        for demo_query in collection.queries[:4]:
            photo = demo_query.path.read_bytes()
            plain = index.search(
                photo, SearchOptions(scoring=WGC, preverify=PreverifyOptions(candidates=0))
            )
            with index.view() as view:
                query = Query.for_features(view, index.extract(photo), options)
                voted = query.run()
                ranking = query.rank()
            assert "preverify" in voted.timing_ms and "preverify" not in plain.timing_ms
            assert voted.hits[0].image_id == plain.hits[0].image_id == demo_query.image_id
            assert voted.hits[0].verified and plain.hits[0].verified
            # Every candidate was either verified in full or skipped by the rule.
            assert query.skipped and not query.skipped & set(query.found)
            listed = np.array(sorted(query.skipped | set(query.found)), np.int64)
            counts = ranking.votes.counts_of(listed)
            by_pk = dict(zip(listed.tolist(), counts.tolist(), strict=True))
            assert all(by_pk[pk] < VOTES for pk in query.skipped)
            assert all(by_pk[pk] >= VOTES for pk in query.found)


def test_an_unsure_ranking_verifies_the_candidates_the_vote_skipped(
    built_index: BuiltIndex,
) -> None:
    """A vote no candidate passes verifies nothing; with the fallback, the skipped
    candidates are verified after all, and the right image is found verified."""
    collection = built_index.collection
    with VisualIndex.open(built_index.path) as index:
        count = index.store.count_images()
        strict = PreverifyOptions(candidates=count, head=0, min_votes=10**6, fallback=0)
        for demo_query in collection.queries[:2]:
            photo = demo_query.path.read_bytes()
            features = index.extract(photo)
            with index.view() as view:
                without = Query.for_features(
                    view, features, SearchOptions(scoring=WGC, preverify=strict)
                )
                lost = without.run()
                fallback = replace(strict, fallback=count)
                query = Query.for_features(
                    view, features, SearchOptions(scoring=WGC, preverify=fallback)
                )
                found = query.run()
            assert not without.found and not any(h.verified for h in lost.hits)
            assert len(without.skipped) == count
            assert found.hits[0].image_id == demo_query.image_id and found.hits[0].verified
            assert not query.skipped and len(query.found) == count
