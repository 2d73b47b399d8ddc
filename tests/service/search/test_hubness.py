"""Hubness damping (`hubness`, `hub_survey`): the sample, the neighbour scores, the factors,
and their effect on a ranking after `prepare`."""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from demo_index import BuiltIndex, copy_index

from viewfinder.service.search.hubness import (
    HubnessOptions,
    NeighbourScores,
    hub_factors,
    median_hubness,
    sample_ids,
)
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.scoring import ScoringOptions
from viewfinder.service.search.visual_index import VisualIndex

#: Every image of the small test collection surveyed.
WHOLE = HubnessOptions(max_fraction=1.0, min_sample=1)


def test_a_collection_is_surveyed_only_when_the_sample_is_a_small_part_of_it() -> None:
    options = HubnessOptions(sample=600)
    assert not options.surveys(5999) and options.surveys(6000)
    # The default sample grows with the collection, a tenth of it, up to 1 500 images.
    default = HubnessOptions()
    sizes = [default.sample_size(n) for n in (5999, 6000, 9999, 15000, 10**6)]
    assert sizes == [0, 600, 999, 1500, 1500]
    assert not HubnessOptions(sample=0).surveys(10**6)
    assert WHOLE.surveys(12) and HubnessOptions(sample=1).surveys(10)
    with pytest.raises(ValueError):
        HubnessOptions(max_fraction=0.0)


def test_the_sample_depends_on_the_ids_alone() -> None:
    ids = [f"photo-{i}.jpg" for i in range(50)]
    sample = sample_ids(ids, 7)
    assert sample == sample_ids(list(reversed(ids)), 7) == sample_ids(set(ids), 7)
    digests = sorted(hashlib.sha256(i.encode()).digest() for i in ids)[:7]
    assert [hashlib.sha256(i.encode()).digest() for i in sample] == digests
    assert sorted(sample_ids(ids, 500)) == sorted(ids)


def test_neighbour_scores_keep_each_images_best_and_leave_the_query_out() -> None:
    rng = np.random.default_rng(0)
    rows = rng.random((30, 9))
    best = NeighbourScores(9, neighbours=3)
    for q, row in enumerate(rows):
        best.add(row, own_pk=q % 9)
    masked = rows.copy()
    masked[np.arange(30), np.arange(30) % 9] = 0.0
    expected = -np.sort(-masked, axis=0)[2]  # the third best
    np.testing.assert_allclose(best.hubness(), expected)
    short = NeighbourScores(4, neighbours=2)
    short.add(np.array([0.5, 0.2]))  # a vector shorter than the pks: the rest score 0
    np.testing.assert_allclose(short.hubness(), [0.0, 0.0, 0.0, 0.0])  # one query only
    short.add(np.array([0.1, 0.4, 0.3]))
    np.testing.assert_allclose(short.hubness(), [0.1, 0.2, 0.0, 0.0])
    # One strong score (a sampled image showing the same thing) does not make a hub.
    single = NeighbourScores(2, neighbours=3)
    for row in ([0.9, 0.01], [0.01, 0.2], [0.0, 0.3], [0.02, 0.25]):
        single.add(np.array(row))
    np.testing.assert_allclose(single.hubness(), [0.01, 0.2])


def test_factors_damp_images_above_the_median_and_never_raise_a_score() -> None:
    hubness = np.array([0.0, 0.01, 0.01, 0.02, 0.1, 0.5])
    median = median_hubness([hubness[:3], hubness[3:]])
    assert median == pytest.approx(0.02)  # over the positive values of every part
    factors = hub_factors(hubness, median, strength=2.0)
    assert factors.dtype == np.float32
    np.testing.assert_allclose(factors, [1, 1, 1, 1, 11 / 3, 51 / 3], rtol=1e-6)
    np.testing.assert_array_equal(hub_factors(hubness, 0.0, 2.0), np.ones(6))
    np.testing.assert_array_equal(hub_factors(hubness, median, 0.0), np.ones(6))
    with pytest.raises(ValueError):
        HubnessOptions(neighbours=0)


def test_prepare_stores_the_factors_and_rankings_divide_by_them(
    built_index: BuiltIndex, tmp_path: Path
) -> None:
    location = copy_index(built_index.path, tmp_path / "index")
    with VisualIndex.open(location) as index:
        index.prepare(hubness=HubnessOptions(sample=0))
        assert index.store.stored_weighting().hub_factors is None
        index.prepare()  # 600 queries: more than a tenth of the demo collection
        assert index.store.stored_weighting().hub_factors is None
        index.prepare(hubness=WHOLE)
        factors = index.store.stored_weighting().hub_factors
        pks = {index.get(i).pk for i in index.live_image_ids()}
        assert factors.size == max(pks) + 1 and (factors >= 1).all() and (factors > 1).any()
        damped = SearchOptions(top_k=50, verify="none")
        undamped = replace(damped, scoring=replace(ScoringOptions(), hubness=False))
        query = sorted(built_index.collection.queries_dir.glob("*.jpg"))[0].read_bytes()
        plain = {h.image_id: h.bow_score for h in index.search(query, undamped).hits}
        hits = index.search(query, damped).hits
        assert hits
        for hit in hits:
            pk = index.get(hit.image_id).pk
            assert hit.bow_score == pytest.approx(plain[hit.image_id] / factors[pk], rel=1e-6)
