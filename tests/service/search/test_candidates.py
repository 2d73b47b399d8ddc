"""Verifying a shortlist: its descriptor matching chunk by chunk while threads fit the
chunk before, and without the candidates that cannot reach the top k."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np
import pytest
from demo_index import BuiltIndex
from synthetic_matches import DB_SIZE, PERSPECTIVE, make_scene

from viewfinder.indexer.features import Features
from viewfinder.service.search.candidates import (
    Candidate,
    VerifyPlan,
    code_matches,
    query_side,
    verify_candidates,
)
from viewfinder.service.search.query import Query, SearchOptions
from viewfinder.service.search.visual_index import VisualIndex

SCENE = make_scene(PERSPECTIVE, seed=3, num=400, outlier_fraction=0.3)
FEATURES = Features(
    SCENE.query_keypoints, np.zeros((len(SCENE.query_keypoints), 128), np.float32), 1000, 800
)


def _plan(options: SearchOptions) -> VerifyPlan:
    return VerifyPlan(options.verify, options.verification, options.top_k)


def _candidates(count: int = 30) -> list[Candidate]:
    """`count` candidates sharing the scene's geometry, with ever fewer tentative matches
    (so ever fewer inliers): candidate i keeps the first 400 − 13·i matches."""
    out = []
    for i in range(count):
        keep = SCENE.matches[: max(len(SCENE.matches) - 13 * i, 0)]
        out.append(Candidate(i + 1, SCENE.db_keypoints, keep, DB_SIZE))
    return out


def _chunks(candidates: list[Candidate], size: int = 8) -> list[list[Candidate]]:
    return [candidates[i : i + size] for i in range(0, len(candidates), size)]


@pytest.mark.parametrize("verify", ["ransac", "hough"])
@pytest.mark.parametrize("top_k", [100, 3])
def test_threads_give_the_results_of_one_thread(verify: str, top_k: int) -> None:
    """The same candidates verified (also those a bar leaves out) and the same results."""
    options = SearchOptions(top_k=top_k, verify=verify)
    alone = verify_candidates(_chunks(_candidates()), _plan(options), FEATURES)
    with ThreadPoolExecutor(4) as pool:
        threaded = verify_candidates(_chunks(_candidates()), _plan(options), FEATURES, pool)
    assert alone.keys() == threaded.keys()
    for pk, result in alone.items():
        assert threaded[pk].num_inliers == result.num_inliers
        if result.query_from_db is not None:
            np.testing.assert_allclose(threaded[pk].query_from_db, result.query_from_db, atol=1e-9)


def test_candidates_that_cannot_reach_the_top_k_are_not_verified() -> None:
    plan = _plan(SearchOptions(top_k=100))
    everything = verify_candidates(_chunks(_candidates()), plan, FEATURES)
    assert len(everything) == 30
    few = verify_candidates(_chunks(_candidates()), _plan(SearchOptions(top_k=2)), FEATURES)
    assert len(few) < len(everything)  # the later chunks' small candidates were skipped …
    best = sorted(everything.items(), key=lambda kv: -kv[1].num_inliers)[:2]
    for pk, result in best:  # … and the top two are those of verifying everything
        assert few[pk].num_inliers == result.num_inliers
    bar = sorted((r.num_inliers for r in few.values()), reverse=True)[1]
    for candidate in _candidates():
        if candidate.pk not in few:
            assert (
                len(candidate.matches) + 1 < bar
            )  # skipped only when its score could not reach the top two


def test_no_candidates() -> None:
    assert verify_candidates([], _plan(SearchOptions()), FEATURES) == {}
    assert verify_candidates([[], []], _plan(SearchOptions()), FEATURES) == {}


@pytest.mark.parametrize("verify", ["ransac", "hough"])
def test_inlier_pairs_are_kept_only_when_the_plan_asks(verify: str) -> None:
    options = SearchOptions(top_k=100, verify=verify)
    plain = verify_candidates([_candidates(5)], _plan(options), FEATURES)
    asked = verify_candidates([_candidates(5)], replace(_plan(options), max_pairs=50), FEATURES)
    assert all(r.inlier_pairs is None for r in plain.values())
    for candidate in _candidates(5):
        result = asked[candidate.pk]
        assert result.found and result.num_inliers > 50
        assert result.inlier_pairs is not None and result.inlier_pairs.shape == (50, 4)
        first = candidate.matches[np.flatnonzero(result.inliers)[0]]
        np.testing.assert_array_equal(
            result.inlier_pairs[0],
            np.r_[SCENE.query_keypoints[first[0], :2], SCENE.db_keypoints[first[1], :2]],
        )
        assert result.num_inliers == plain[candidate.pk].num_inliers


def test_descriptor_matching_in_chunks_gives_the_matches_of_one_call(
    built_index: BuiltIndex,
) -> None:
    """Each candidate's matches depend on the query and on it alone: matched in chunks with
    the query's side computed once, every candidate gets the matches of one call."""
    photo = built_index.collection.queries[0].path.read_bytes()
    with VisualIndex.open(built_index.path, verify_threads=1) as index, index.view() as view:
        terms = Query.for_features(view, index.extract(photo), SearchOptions()).terms
        stored = view.reader.keypoints(list(range(1, 100)))
        codes = view.reader.descriptor_codes(list(stored))
        databases = [(stored[pk][1], codes[pk]) for pk in sorted(stored)]
        options = SearchOptions().verification.descriptor_matching
        alone = code_matches(view.tree, terms, databases, options)
        side = query_side(view.tree, terms, options)
        chunked = [
            m
            for i in range(0, len(databases), 3)
            for m in code_matches(view.tree, terms, databases[i : i + 3], options, side)
        ]
    assert len(alone) == len(chunked) == len(databases)
    assert sum(len(m) for m in alone) > 0
    for one, part in zip(alone, chunked, strict=True):
        np.testing.assert_array_equal(part, one)


@pytest.mark.parametrize("verify", ["ransac", "hough"])
def test_a_shortlist_verified_in_small_chunks_gives_the_hits_of_one_chunk(
    built_index: BuiltIndex, verify: str
) -> None:
    """The chunks only pace the work: the hits, inliers and poses are those of matching
    and fitting the whole shortlist at once."""
    photo = built_index.collection.queries[0].path.read_bytes()
    answers = []
    with VisualIndex.open(built_index.path) as index:
        for chunk in (1000, 2):
            verification = replace(SearchOptions().verification, chunk=chunk)
            options = SearchOptions(verify=verify, top_k=5, verification=verification)
            answers.append(index.search(photo, options).hits)
    assert answers[0] and any(hit.verified for hit in answers[0])
    assert [(h.image_id, h.num_inliers) for h in answers[1]] == [
        (h.image_id, h.num_inliers) for h in answers[0]
    ]
