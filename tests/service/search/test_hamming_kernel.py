"""The compiled kernels of Hamming scoring (`hamming_kernel`) against the numpy path of
`hamming_scoring`, on random postings with many words, words of several query features,
postings of tf > 1, featureless words, pks past the catalogue and dead images, under every
combination of the scoring options: the same passing pairs, the same votes and
populations, scores equal up to reassociation and the same rankings."""

from __future__ import annotations

import itertools
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from viewfinder.indexer.weighting import WeightingOptions
from viewfinder.service.search import hamming_kernel
from viewfinder.service.search.hamming_scoring import HammingPass, Population, QueryFeatures
from viewfinder.service.search.scoring import (
    DatabaseBurstiness,
    ImageWeights,
    QueryVector,
    ScoringOptions,
    top_candidates,
)
from viewfinder.storage.inverted_file import Postings

WEIGHTING = WeightingOptions()
RTOL = 1e-9

needs_numba = pytest.mark.skipif(hamming_kernel.njit is None, reason="numba is not installed")


@dataclass(frozen=True)
class Case:
    vector: QueryVector
    features: QueryFeatures
    postings: Postings
    images: ImageWeights


def _flipped(rng: np.random.Generator, centres: np.ndarray, bits: int) -> np.ndarray:
    """Each of `centres` with up to `bits` of its 64 bits flipped at random."""
    mask = np.zeros(centres.size, np.uint64)
    for _ in range(bits):
        mask |= np.uint64(1) << rng.integers(0, 64, centres.size).astype(np.uint64)
    return centres ^ mask


def _case(
    seed: int,
    num_pks: int = 400,
    max_tf: int = 4,
    dtype: type = np.int32,
    tf_dtype: type = np.uint16,
    shuffled: bool = False,
) -> Case:
    """Random postings of 60 words: 1 to 5 query features each (10 words none, and 7
    features of words not weighted), one to three runs of ascending pks per word (some
    past `num_pks`; in random order with `shuffled`), a third of the postings of tf up to
    `max_tf`, signatures mostly near their word's query features, a tenth of the images
    dead, and angle and scale codes."""
    rng = np.random.default_rng(seed)
    num_words = 60
    words = np.sort(rng.choice(10_000, num_words, replace=False)).astype(np.int64)
    per_word = rng.integers(1, 6, num_words)
    per_word[rng.choice(num_words, 10, replace=False)] = 0
    centres = rng.integers(0, 2**64, num_words, dtype=np.uint64)
    positions = np.r_[np.repeat(np.arange(num_words), per_word), -np.ones(7, np.int64)]
    rng.shuffle(positions)
    signatures = _flipped(rng, centres[np.maximum(positions, 0)], 10)
    idf = rng.uniform(0.5, 6.0, num_words)
    weights = rng.uniform(0.1, 1.0, num_words)
    vector = QueryVector(words, idf, weights / np.sqrt((weights**2).sum()))
    pk_parts, index_parts = [], []
    for w in range(num_words):
        for _ in range(int(rng.integers(1, 4))):
            count = int(rng.integers(1, min(120, num_pks)))
            pks = np.sort(rng.choice(num_pks + num_pks // 10, count, replace=False))
            pk_parts.append(rng.permutation(pks) if shuffled else pks)
            index_parts.append(np.full(pks.size, w))
    pks, word_index = np.concatenate(pk_parts), np.concatenate(index_parts)
    tfs = np.where(rng.random(pks.size) < 0.3, rng.integers(1, max_tf + 1, pks.size), 1)
    occurrence_word = np.repeat(word_index, tfs)
    near = rng.random(occurrence_word.size) < 0.7
    random = rng.integers(0, 2**64, near.size, dtype=np.uint64)
    db_signatures = np.where(near, _flipped(rng, centres[occurrence_word], 12), random)
    postings = Postings(
        word_index.astype(dtype),
        pks.astype(dtype),
        tfs.astype(tf_dtype),
        db_signatures,
        rng.integers(0, 1 << 16, occurrence_word.size).astype(np.uint16),
    )
    images = ImageWeights(rng.uniform(1.0, 3.0, num_pks), rng.random(num_pks) > 0.1)
    query_geometry = rng.integers(0, 1 << 16, positions.size).astype(np.uint16)
    return Case(vector, QueryFeatures(positions, signatures, query_geometry), postings, images)


def _pass(
    case: Case, options: ScoringOptions, kernel: str, monkeypatch: pytest.MonkeyPatch
) -> HammingPass:
    monkeypatch.setenv(hamming_kernel.KERNEL_VARIABLE, kernel)
    voting = HammingPass(case.vector, case.features, case.postings, WEIGHTING, options)
    assert (voting.voter.compiled is not None) is (kernel == "numba")
    return voting


def _assert_same(
    case: Case,
    options: ScoringOptions,
    monkeypatch: pytest.MonkeyPatch,
    population: Population | None = None,
) -> None:
    """Both paths: the same kept votes, the same population, scores within `RTOL` and the
    same rankings."""
    numpy_pass = _pass(case, options, "numpy", monkeypatch)
    compiled = _pass(case, options, "numba", monkeypatch)
    alive = case.images.alive
    own, theirs = numpy_pass.population(alive), compiled.population(alive)
    assert theirs.images == own.images
    np.testing.assert_array_equal(theirs.voted_in, own.voted_in)
    kept = [np.concatenate(part) for part in zip(*numpy_pass.voter.pending, strict=True)]
    compiled_kept = list(compiled.voter.pending[0]) if compiled.voter.pending else []
    assert len(kept) == len(compiled_kept)
    if len(kept) == 3:  # the votes per (feature, posting): numpy's level by level, ours by posting
        kept = [part[np.lexsort((kept[2], kept[0]))] for part in kept]
    for ours, expected_part in zip(compiled_kept, kept, strict=True):
        np.testing.assert_allclose(ours, expected_part, rtol=RTOL, atol=0)
    expected = numpy_pass.scores(case.images, population)
    scored = compiled.scores(case.images, population)
    np.testing.assert_allclose(scored.base, expected.base, rtol=RTOL, atol=0)
    np.testing.assert_allclose(scored.all(), expected.all(), rtol=RTOL, atol=0)
    assert (scored.votes is None) is (expected.votes is None)
    if expected.votes is not None:
        for field in ("pks", "query_codes", "db_codes"):
            np.testing.assert_array_equal(
                getattr(scored.votes, field), getattr(expected.votes, field)
            )
        np.testing.assert_allclose(scored.votes.weights, expected.votes.weights, rtol=RTOL)
    for k in (1, 10, 50):
        ours_top = top_candidates(scored.top(k), k, 0)
        expected_top = top_candidates(expected.top(k), k, 0)
        np.testing.assert_array_equal(ours_top.pks, expected_top.pks)


OPTIONS = [
    ScoringOptions(
        hamming_threshold=threshold,
        burstiness=burstiness,
        inter_burstiness=inter,
        database_burstiness=database,
        weak_geometry=geometry,
        tfidf_weight=tfidf,
    )
    for threshold, burstiness, inter, database, geometry, tfidf in itertools.product(
        [0, 12, 24, 64],
        [True, False],
        [True, False],
        list(DatabaseBurstiness),
        [True, False],
        [0.03, 0.0],
    )
]


@needs_numba
@pytest.mark.parametrize(
    "options",
    OPTIONS,
    ids=lambda o: (
        f"h{o.hamming_threshold}-b{int(o.burstiness)}-i{int(o.inter_burstiness)}"
        f"-{o.database_burstiness.value}-g{int(o.weak_geometry)}-t{o.tfidf_weight}"
    ),
)
def test_both_paths_cast_the_same_votes_under_every_option(options, monkeypatch):
    for seed in (0, 1):
        _assert_same(_case(seed), options, monkeypatch)


@needs_numba
@pytest.mark.parametrize("options", [ScoringOptions(), ScoringOptions(weak_geometry=False)])
def test_both_paths_score_a_shard_under_a_larger_population(options, monkeypatch):
    case = _case(2)
    population = Population(5_000, np.arange(case.features.positions.size) * 7)
    _assert_same(case, options, monkeypatch, population)


@needs_numba
@pytest.mark.parametrize(
    "shape",
    [
        {"max_tf": 1},  # every tf is 1: one occurrence per posting
        {"max_tf": 40},  # long sums of one feature's votes in one posting
        {"dtype": np.int64, "tf_dtype": np.int64},
        {"num_pks": 300_000},  # the images' sums in several tiles
    ],
)
def test_both_paths_agree_on_every_shape_of_postings(shape, monkeypatch):
    for options in (ScoringOptions(), ScoringOptions(weak_geometry=False, inter_burstiness=False)):
        _assert_same(_case(3, **shape), options, monkeypatch)


@needs_numba
def test_postings_out_of_pk_order_score_the_same_up_to_reassociation(monkeypatch):
    case = _case(4, num_pks=200_000, shuffled=True)
    _assert_same(case, ScoringOptions(weak_geometry=False, inter_burstiness=False), monkeypatch)
    _assert_same(case, ScoringOptions(weak_geometry=False), monkeypatch)


@needs_numba
def test_a_level_of_votes_is_summed_as_numpy_sums_it():
    rng = np.random.default_rng(5)
    for size in [*range(1, 40), 127, 128, 129, 130, 200, 1000, 4097, 20_000]:
        values = rng.random(size) * 10.0 ** rng.uniform(-3, 3, size)
        expected = np.add.reduceat(values, [0])[0]
        rest = hamming_kernel._pairwise(values, 1, size - 1) if size > 1 else 0.0
        assert values[0] + rest == expected, size


@needs_numba
def test_the_kernels_release_the_gil_and_run_in_threads(monkeypatch):
    assert hamming_kernel._keep.targetoptions["nogil"]
    assert hamming_kernel._image_sums.targetoptions["nogil"]
    case = _case(6)
    monkeypatch.setenv(hamming_kernel.KERNEL_VARIABLE, "numba")
    expected = HammingPass(case.vector, case.features, case.postings, WEIGHTING).scores(case.images)
    results: list[np.ndarray] = []

    def score() -> None:
        voting = HammingPass(case.vector, case.features, case.postings, WEIGHTING)
        results.append(voting.scores(case.images).all())

    threads = [threading.Thread(target=score) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(results) == 4
    for result in results:
        np.testing.assert_array_equal(result, expected.all())


@needs_numba
def test_signatures_must_cover_every_occurrence(monkeypatch):
    case = _case(7)
    short = Postings(
        case.postings.word_index,
        case.postings.image_pks,
        case.postings.tfs,
        case.postings.signatures[:-1],
        case.postings.geometry,
    )
    monkeypatch.setenv(hamming_kernel.KERNEL_VARIABLE, "numba")
    with pytest.raises(ValueError, match="signature per occurrence"):
        HammingPass(case.vector, case.features, short, WEIGHTING)


def test_without_numba_the_numpy_path_scores(monkeypatch):
    monkeypatch.setattr(hamming_kernel, "njit", None)
    monkeypatch.delenv(hamming_kernel.KERNEL_VARIABLE, raising=False)
    assert not hamming_kernel.enabled()
    case = _case(8)
    voting = HammingPass(case.vector, case.features, case.postings, WEIGHTING)
    assert voting.voter.compiled is None
    assert voting.scores(case.images).all().max() > 0


def test_the_environment_variable_forces_the_numpy_path(monkeypatch):
    monkeypatch.setenv(hamming_kernel.KERNEL_VARIABLE, "numpy")
    assert not hamming_kernel.enabled()
    monkeypatch.setenv(hamming_kernel.KERNEL_VARIABLE, "numba")
    assert hamming_kernel.enabled() is (hamming_kernel.njit is not None)


def test_the_modules_import_and_score_when_numba_cannot_be_imported():
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import viewfinder.service.search.hamming_kernel as hamming_kernel\n"
        "assert hamming_kernel.njit is None and not hamming_kernel.enabled()\n"
        f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from test_hamming_kernel import _case, WEIGHTING\n"
        "from viewfinder.service.search.hamming_scoring import HammingPass\n"
        "case = _case(9)\n"
        "voting = HammingPass(case.vector, case.features, case.postings, WEIGHTING)\n"
        "assert voting.voter.compiled is None\n"
        "assert voting.scores(case.images).all().max() > 0\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
