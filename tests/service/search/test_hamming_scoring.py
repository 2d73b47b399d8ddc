"""Hamming-embedding scoring over the inverted file, checked against a direct loop over
every (query feature, database feature) pair of a word, on an index written, deleted
from and compacted through `IndexStore`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from viewfinder.indexer.weighting import WeightingOptions, term_weights
from viewfinder.service.search.hamming_scoring import HammingScores
from viewfinder.service.search.ranking import RankingQuery, rank
from viewfinder.service.search.scoring import (
    DatabaseBurstiness,
    Norm,
    ScoringOptions,
    query_vector,
    within_budget,
)
from viewfinder.service.search.snapshot import load_snapshot
from viewfinder.service.search.visual_index import entry_norms, freeze_weighting
from viewfinder.service.search.weak_geometry import GeometricVotes, WeakGeometryOptions
from viewfinder.storage.catalogue import NewImage
from viewfinder.storage.index_store import IndexStore

NUM_WORDS = 40
WEIGHTING = WeightingOptions(tf_power=0.5)


def _signatures(rng: np.random.Generator, size: int) -> np.ndarray:
    return rng.integers(0, 2**63, size, dtype=np.int64).astype(np.uint64) * np.uint64(
        2
    ) + rng.integers(0, 2, size).astype(np.uint64)


def _flip(rng: np.random.Generator, signatures: np.ndarray, bits: int) -> np.ndarray:
    """`signatures` with `bits` random bits flipped in each."""
    out = signatures.copy()
    for i in range(out.size):
        for b in rng.choice(64, bits, replace=False):
            out[i] ^= np.uint64(1) << np.uint64(b)
    return out


def _entry(
    image_id: str,
    rng: np.random.Generator,
    words: np.ndarray | None = None,
    signatures: np.ndarray | None = None,
) -> NewImage:
    if words is None:
        words = np.minimum(rng.zipf(1.4, int(rng.integers(5, 40))) - 1, NUM_WORDS - 1)
    words = np.asarray(words, np.int32)
    keypoints = np.c_[
        rng.uniform(0, 100, words.size),
        rng.uniform(0, 100, words.size),
        np.full(words.size, 3.0),
        np.zeros(words.size),
    ].astype(np.float32)
    return NewImage(
        image_id=image_id,
        width=100,
        height=100,
        keypoints=keypoints,
        words=words,
        signatures=_signatures(rng, words.size) if signatures is None else signatures,
    )


def _kept_pairs(
    e: NewImage, query_words: np.ndarray, query_sigs: np.ndarray, options: ScoringOptions
) -> list[tuple[int, int, float]]:
    """The (query feature, database feature, vote factor) pairs of image `e` that vote,
    by the definition: same word, within the Hamming threshold, then database-side
    burstiness (a database feature's nearest query feature, ties to the first; or √k)."""
    pairs = [
        (i, j, bin(int(qs) ^ int(ds)).count("1"))
        for i, (qw, qs) in enumerate(zip(query_words, query_sigs, strict=True))
        for j, (dw, ds) in enumerate(zip(e.words, e.signatures, strict=True))
        if dw == qw and bin(int(qs) ^ int(ds)).count("1") <= options.hamming_threshold
    ]
    per_db = {j: [p for p in pairs if p[1] == j] for _, j, _ in pairs}
    mode = options.database_burstiness
    if mode is DatabaseBurstiness.SQRT:
        return [(i, j, 1 / np.sqrt(len(per_db[j]))) for i, j, _ in pairs]
    if mode is DatabaseBurstiness.BEST:
        best = {j: min(group, key=lambda p: (p[2], p[0])) for j, group in per_db.items()}
        return [(i, j, 1.0) for i, j, h in pairs if best[j][0] == i]
    return [(i, j, 1.0) for i, j, _ in pairs]


def _direct(
    entries: Sequence[NewImage],
    idf: np.ndarray,
    query_words: np.ndarray,
    query_sigs: np.ndarray,
    options: ScoringOptions,
) -> dict[str, float]:
    """Score of each image by the definition: a loop over every pair of a word."""
    weighted = idf[query_words] > 0
    q_tf = np.bincount(query_words[weighted], minlength=NUM_WORDS)
    q_norm = np.sqrt(((term_weights(q_tf, WEIGHTING) * idf) ** 2).sum())
    words, sigs = query_words[weighted], query_sigs[weighted]
    kept = {e.image_id: _kept_pairs(e, words, sigs, options) for e in entries}
    # Inter-image burstiness: each query feature's own idf, from the images it votes in.
    feature_idf = [
        np.log(
            len(entries) / max(sum(any(p[0] == i for p in kept[e.image_id]) for e in entries), 1)
        )
        for i in range(words.size)
    ]
    out = {}
    for e in entries:
        d_tf = np.bincount(e.words, minlength=NUM_WORDS)
        d_norm = np.sqrt(((term_weights(d_tf, WEIGHTING) * idf) ** 2).sum())
        total = 0.0
        for i, qw in enumerate(words):
            votes = []
            weight = idf[qw] * feature_idf[i] if options.inter_burstiness else idf[qw] ** 2
            for _, j, factor in (p for p in kept[e.image_id] if p[0] == i):
                h = bin(int(sigs[i]) ^ int(e.signatures[j])).count("1")
                votes.append(weight * np.exp(-((h / options.hamming_sigma) ** 2)) * factor)
            if votes:
                total += sum(votes) / (np.sqrt(len(votes)) if options.burstiness else 1.0)
        if total > 0:
            out[e.image_id] = total / (q_norm * d_norm)
    return out


@pytest.fixture
def store(tmp_path: Path) -> IndexStore:
    s = IndexStore(tmp_path / "index.sqlite")
    yield s
    s.close()


def _add(store: IndexStore, entries: Sequence[NewImage]) -> None:
    store.add_images(entries, entry_norms(entries, NUM_WORDS, WEIGHTING))


def _ranked(
    store: IndexStore, words: np.ndarray, sigs: np.ndarray | None, options: ScoringOptions
) -> dict[str, float]:
    with store.read() as reader:
        ranking = rank(
            reader,
            load_snapshot(reader, NUM_WORDS),
            RankingQuery(words, sigs),
            100,
            WEIGHTING,
            options,
        )
    ids = {r.pk: r.image_id for r in store.images_by_pk(ranking.pks.tolist()).values()}
    return {ids[int(pk)]: float(s) for pk, s in zip(ranking.pks, ranking.scores, strict=True)}


@pytest.mark.parametrize(
    "options",
    [
        ScoringOptions(tfidf_weight=0),
        ScoringOptions(burstiness=False, tfidf_weight=0),
        ScoringOptions(hamming_threshold=40, hamming_sigma=9.0, tfidf_weight=0),
        ScoringOptions(burstiness=False, hamming_threshold=40, tfidf_weight=0),
        ScoringOptions(inter_burstiness=True, tfidf_weight=0),
        ScoringOptions(
            inter_burstiness=True, burstiness=False, hamming_threshold=40, tfidf_weight=0
        ),
        ScoringOptions(database_burstiness="best", tfidf_weight=0),
        ScoringOptions(database_burstiness="sqrt", tfidf_weight=0),
        ScoringOptions(database_burstiness="best", hamming_threshold=40, tfidf_weight=0),
        ScoringOptions(
            database_burstiness="sqrt", inter_burstiness=False, hamming_threshold=40, tfidf_weight=0
        ),
    ],
)
def test_scores_equal_the_direct_loop_after_deletes_and_compaction(store, options):
    rng = np.random.default_rng(0)
    entries = [_entry(f"img{i}", rng) for i in range(16)]
    # Near copies of img3's features, so that some pairs fall under every threshold.
    q = entries[3]
    query_words = np.concatenate([q.words, q.words[:5], [NUM_WORDS - 1]]).astype(np.int32)
    query_sigs = np.concatenate(
        [_flip(rng, q.signatures, 6), _flip(rng, q.signatures[:5], 20), _signatures(rng, 1)]
    )
    _add(store, entries[:7])
    _add(store, entries[7:])
    assert store.delete_image("img5")
    live = [e for e in entries if e.image_id != "img5"]
    for compacted in (False, True):
        idf = freeze_weighting(store, NUM_WORDS, WEIGHTING).idf.astype(np.float64)
        if compacted:
            store.compact()
            assert store.num_segments() == 1
        got = _ranked(store, query_words, query_sigs, options)
        expected = _direct(live, idf, query_words, query_sigs, options)
        assert got.keys() == expected.keys() and "img3" in got
        for image_id, score in expected.items():
            assert got[image_id] == pytest.approx(score, rel=1e-9)
        assert next(iter(got)) == "img3"


def test_the_tf_idf_share_is_added_to_the_hamming_scores(store):
    rng = np.random.default_rng(4)
    entries = [_entry(f"img{i}", rng) for i in range(10)]
    _add(store, entries)
    freeze_weighting(store, NUM_WORDS, WEIGHTING)
    words = entries[4].words
    sigs = _flip(rng, entries[4].signatures, 4)
    he = _ranked(store, words, sigs, ScoringOptions(tfidf_weight=0))
    tfidf = _ranked(store, words, sigs, ScoringOptions(hamming=False))
    mixed = _ranked(store, words, sigs, ScoringOptions(tfidf_weight=0.25))
    assert set(mixed) == set(he) | set(tfidf)
    for image_id, score in mixed.items():
        assert score == pytest.approx(
            he.get(image_id, 0.0) + 0.25 * tfidf.get(image_id, 0.0), rel=1e-9
        )
    with pytest.raises(ValueError):
        ScoringOptions(tfidf_weight=-1)


def test_signatures_survive_compaction_in_posting_order(store):
    rng = np.random.default_rng(1)
    entries = [_entry(f"img{i}", rng) for i in range(9)]
    for part in (entries[:3], entries[3:6], entries[6:]):
        _add(store, part)
    store.delete_image("img4")
    store.compact()
    read = store.read_postings(np.arange(NUM_WORDS))
    assert read.signatures is not None and read.signatures.size == int(read.tfs.sum())
    pk_of = {store.get_image(e.image_id).pk: e for e in entries if e.image_id != "img4"}
    start = 0
    for w, pk, tf in zip(read.word_index, read.image_pks, read.tfs, strict=True):
        e = pk_of[int(pk)]
        expected = sorted(e.signatures[e.words == w].tolist())
        assert sorted(read.signatures[start : start + tf].tolist()) == expected
        start += int(tf)


def test_an_index_without_signatures_is_scored_by_tf_idf(store):
    rng = np.random.default_rng(2)
    signed = [_entry(f"img{i}", rng) for i in range(6)]
    unsigned = [NewImage(**{**e.__dict__, "signatures": None}) for e in signed]
    _add(store, unsigned)
    freeze_weighting(store, NUM_WORDS, WEIGHTING)
    words, sigs = signed[2].words, signed[2].signatures
    plain = _ranked(store, words, None, ScoringOptions(hamming=False))
    assert _ranked(store, words, sigs, ScoringOptions()) == plain
    # One unsigned segment among signed ones: the words it holds have no complete
    # signatures, so the query falls back to tf-idf rather than miss its votes.
    _add(store, [_entry("signed", rng, words=words)])
    freeze_weighting(store, NUM_WORDS, WEIGHTING)
    assert store.read_postings(np.unique(words)).signatures is None
    store.compact()
    assert store.read_postings(np.unique(words)).signatures is None


def test_signatures_must_match_the_keypoints(store):
    rng = np.random.default_rng(3)
    bad = _entry("bad", rng)
    with pytest.raises(ValueError, match="signatures"):
        _add(store, [NewImage(**{**bad.__dict__, "signatures": bad.signatures[:-1]})])
    with pytest.raises(ValueError, match="signatures"):
        _add(store, [NewImage(**{**bad.__dict__, "signatures": bad.signatures.astype(np.int64)})])
    assert store.count_images() == 0


@pytest.mark.parametrize(
    "options", [ScoringOptions(tfidf_weight=0), ScoringOptions(burstiness=False, tfidf_weight=0)]
)
def test_scores_equal_the_direct_loop_when_every_tf_is_one(store, options):
    # Distinct words per image: each posting is one occurrence (the scoring's fast path).
    rng = np.random.default_rng(5)
    entries = [
        _entry(f"img{i}", rng, words=rng.choice(NUM_WORDS, int(rng.integers(5, 30)), replace=False))
        for i in range(12)
    ]
    q = entries[2]
    query_words = np.concatenate([q.words, q.words[:4], q.words[:2]]).astype(np.int32)
    query_sigs = np.concatenate(
        [
            _flip(rng, q.signatures, 5),
            _flip(rng, q.signatures[:4], 12),
            _flip(rng, q.signatures[:2], 22),
        ]
    )
    _add(store, entries[:5])
    _add(store, entries[5:])
    idf = freeze_weighting(store, NUM_WORDS, WEIGHTING).idf.astype(np.float64)
    read = store.read_postings(np.unique(query_words))
    assert int(read.tfs.max()) == 1
    got = _ranked(store, query_words, query_sigs, options)
    expected = _direct(entries, idf, query_words, query_sigs, options)
    assert got.keys() == expected.keys() and next(iter(got)) == "img2"
    for image_id, score in expected.items():
        assert got[image_id] == pytest.approx(score, rel=1e-9)


def test_a_posting_budget_reads_the_rarest_words_only(store):
    rng = np.random.default_rng(7)
    entries = [_entry(f"img{i}", rng) for i in range(30)]
    _add(store, entries)
    idf = freeze_weighting(store, NUM_WORDS, WEIGHTING).idf.astype(np.float64)
    words = np.concatenate([e.words[:6] for e in entries[:8]]).astype(np.int32)
    signatures = np.concatenate([e.signatures[:6] for e in entries[:8]])
    with store.read() as reader:
        snapshot = load_snapshot(reader, NUM_WORDS)
        full = rank(
            reader,
            snapshot,
            RankingQuery(words, signatures),
            100,
            WEIGHTING,
            ScoringOptions(max_postings=0),
        )
        capped = rank(
            reader,
            snapshot,
            RankingQuery(words, signatures),
            100,
            WEIGHTING,
            ScoringOptions(max_postings=full.num_postings // 3),
        )
        roomy = rank(
            reader,
            snapshot,
            RankingQuery(words, signatures),
            100,
            WEIGHTING,
            ScoringOptions(max_postings=full.num_postings),
        )
    assert 0 < capped.num_postings <= full.num_postings // 3
    assert roomy.num_postings == full.num_postings and np.array_equal(roomy.scores, full.scores)
    # What the cap keeps: the rarest words, whose postings fit it.
    vector = query_vector(words, idf, WEIGHTING, Norm.L2)
    kept = within_budget(vector, 30, full.num_postings // 3)
    assert kept.words.size < vector.words.size
    assert kept.idf.min() >= np.setdiff1d(vector.idf, kept.idf).max()
    assert (30 * np.exp(-kept.idf)).sum() <= full.num_postings // 3 + 1e-6
    assert within_budget(vector, 30, 0) is vector


def test_database_side_burstiness_damps_a_feature_that_many_query_features_match(store):
    """A database feature matched by several query features of its word votes less."""
    rng = np.random.default_rng(5)
    entries = [_entry(f"img{i}", rng) for i in range(8)]
    q = entries[2]
    # Every query feature three times over: each database feature of img2 passes with 3.
    query_words = np.tile(q.words, 3)
    query_sigs = np.concatenate([_flip(rng, q.signatures, 2) for _ in range(3)])
    _add(store, entries)
    freeze_weighting(store, NUM_WORDS, WEIGHTING)
    scores = {
        mode: _ranked(store, query_words, query_sigs, ScoringOptions(database_burstiness=mode))
        for mode in DatabaseBurstiness
    }
    none, sqrt, best = (scores[m]["img2"] for m in DatabaseBurstiness)
    assert best < sqrt < none


def _with_geometry(rng: np.random.Generator, entries: list[NewImage]) -> list[NewImage]:
    return [
        NewImage(
            **{**e.__dict__, "geometry": rng.integers(0, 2**16, e.words.size).astype(np.uint16)}
        )
        for e in entries
    ]


def _wgc_direct(
    entries: Sequence[NewImage],
    idf: np.ndarray,
    query: tuple[np.ndarray, np.ndarray, np.ndarray],
    options: ScoringOptions,
) -> dict[str, float]:
    """Weakly consistent scores by the definition: every voting pair's weight (Hamming,
    burstiness on both sides, inter-image idf) into its image's angle and scale histograms,
    `min` of their fullest `peak_width` adjacent bins, plus the tf-idf share."""
    query_words, query_sigs, query_geometry = query
    weighted = idf[query_words] > 0
    words, sigs, geometry = query_words[weighted], query_sigs[weighted], query_geometry[weighted]
    q_tf = np.bincount(words, minlength=NUM_WORDS)
    q_norm = np.sqrt(((term_weights(q_tf, WEIGHTING) * idf) ** 2).sum())
    kept = {e.image_id: _kept_pairs(e, words, sigs, options) for e in entries}
    voted_in = [
        sum(any(p[0] == i for p in kept[e.image_id]) for e in entries) for i in range(words.size)
    ]
    feature_idf = [np.log(len(entries) / max(n, 1)) for n in voted_in]
    g = options.geometry
    out = {}
    for e in entries:
        d_tf = np.bincount(e.words, minlength=NUM_WORDS)
        d_norm = np.sqrt(((term_weights(d_tf, WEIGHTING) * idf) ** 2).sum())
        by_angle, by_scale = np.zeros(g.angle_bins), np.zeros(g.scale_bins)
        for i, j, factor in kept[e.image_id]:
            n = sum(1 for p in kept[e.image_id] if p[0] == i and e.words[p[1]] == e.words[j])
            h = bin(int(sigs[i]) ^ int(e.signatures[j])).count("1")
            weight = (
                idf[words[i]] * feature_idf[i] if options.inter_burstiness else idf[words[i]] ** 2
            )
            damping = np.sqrt(n) if options.burstiness else 1.0
            vote = weight * np.exp(-((h / options.hamming_sigma) ** 2)) * factor / damping
            turn = ((int(geometry[i]) >> 8) - (int(e.geometry[j]) >> 8)) % 256
            ratio = (int(geometry[i]) & 255) - (int(e.geometry[j]) & 255)
            by_angle[turn * g.angle_bins // 256] += vote
            scale_bin = ratio // g.scale_step + g.half_scale_bins
            by_scale[min(max(scale_bin, 0), g.scale_bins - 1)] += vote

        def peak(hist: np.ndarray, circular: bool) -> float:
            w = min(g.peak_width, hist.size)
            if circular:
                return max(
                    sum(hist[(b + k) % hist.size] for k in range(w)) for b in range(hist.size)
                )
            return max(hist[b : b + w].sum() for b in range(hist.size - w + 1))

        consistent = min(peak(by_angle, True), peak(by_scale, False)) / (q_norm * d_norm)
        share = options.tfidf_weight * _cosine(e, idf, words, q_norm, d_norm)
        if consistent + share > 0:
            out[e.image_id] = consistent + share
    return out


def _cosine(e: NewImage, idf: np.ndarray, words: np.ndarray, q_norm: float, d_norm: float) -> float:
    q = term_weights(np.bincount(words, minlength=NUM_WORDS), WEIGHTING) * idf
    d = term_weights(np.bincount(e.words, minlength=NUM_WORDS), WEIGHTING) * idf
    return float(q @ d) / (q_norm * d_norm)


@pytest.mark.parametrize(
    "options",
    [
        ScoringOptions(weak_geometry=True),
        ScoringOptions(weak_geometry=True, tfidf_weight=0, inter_burstiness=False),
        ScoringOptions(weak_geometry=True, burstiness=False, hamming_threshold=40),
        ScoringOptions(weak_geometry=True, database_burstiness="best", hamming_threshold=40),
        ScoringOptions(
            weak_geometry=True,
            database_burstiness="sqrt",
            geometry=WeakGeometryOptions(angle_bins=16, scale_bin_octaves=1.0, peak_width=1),
        ),
    ],
)
def test_weakly_consistent_scores_equal_the_direct_loop(store, options):
    rng = np.random.default_rng(8)
    entries = _with_geometry(rng, [_entry(f"img{i}", rng) for i in range(12)])
    q = entries[4]
    # The copies of img4's features turned by one angle and scale: their votes agree.
    shifted = ((q.geometry.astype(np.int64) + (40 << 8) + 9) % 2**16).astype(np.uint16)
    query_words = np.concatenate([q.words, q.words[:6]]).astype(np.int32)
    query_sigs = np.concatenate([_flip(rng, q.signatures, 4), _flip(rng, q.signatures[:6], 18)])
    query_geometry = np.concatenate([shifted, shifted[:6]])
    _add(store, entries[:5])
    _add(store, entries[5:])
    assert store.delete_image("img9")
    live = [e for e in entries if e.image_id != "img9"]
    idf = freeze_weighting(store, NUM_WORDS, WEIGHTING).idf.astype(np.float64)
    with store.read() as reader:
        ranking = rank(
            reader,
            load_snapshot(reader, NUM_WORDS),
            RankingQuery(query_words, query_sigs, (), query_geometry),
            100,
            WEIGHTING,
            options,
        )
    ids = {r.pk: r.image_id for r in store.images_by_pk(ranking.pks.tolist()).values()}
    got = {ids[int(pk)]: float(s) for pk, s in zip(ranking.pks, ranking.scores, strict=True)}
    expected = _wgc_direct(live, idf, (query_words, query_sigs, query_geometry), options)
    assert got.keys() == expected.keys() and next(iter(got)) == "img4"
    for image_id, score in expected.items():
        assert got[image_id] == pytest.approx(score, rel=1e-9)


def test_one_bin_of_everything_scores_as_without_geometry(store):
    """With one angle bin and a peak as wide as the scale histogram, weak geometric
    consistency keeps every vote: the scores are those of plain Hamming embedding."""
    rng = np.random.default_rng(9)
    entries = _with_geometry(rng, [_entry(f"img{i}", rng) for i in range(10)])
    q = entries[1]
    words = np.concatenate([q.words, q.words[:4]]).astype(np.int32)
    sigs = np.concatenate([_flip(rng, q.signatures, 5), _flip(rng, q.signatures[:4], 15)])
    geometry = rng.integers(0, 2**16, words.size).astype(np.uint16)
    _add(store, entries)
    freeze_weighting(store, NUM_WORDS, WEIGHTING)
    everything = WeakGeometryOptions(angle_bins=1, peak_width=10**3)
    plain_options = ScoringOptions(weak_geometry=False)
    for base in (plain_options, replace(plain_options, database_burstiness="best")):
        with store.read() as reader:
            snapshot = load_snapshot(reader, NUM_WORDS)
            query = RankingQuery(words, sigs, (), geometry)
            plain = rank(reader, snapshot, query, 100, WEIGHTING, base)
            wgc = rank(
                reader,
                snapshot,
                query,
                100,
                WEIGHTING,
                replace(base, weak_geometry=True, geometry=everything),
            )
        np.testing.assert_array_equal(plain.pks, wgc.pks)
        np.testing.assert_allclose(plain.scores, wgc.scores, rtol=1e-12)


@pytest.mark.parametrize("k", [1, 10, 300])
def test_the_best_k_scored_exactly_are_those_of_scoring_everything(k):
    """`HammingScores.top` scores only the images whose bound can reach the best `k`;
    those `k`, and their scores, are the ones of scoring every image."""
    rng = np.random.default_rng(k)
    size, votes = 5000, 60_000
    options = WeakGeometryOptions()
    geometric = GeometricVotes(
        rng.integers(1, size, votes),
        rng.exponential(1.0, votes),
        rng.integers(0, 2**16, votes).astype(np.uint16),
        rng.integers(0, 2**16, votes).astype(np.uint16),
        options,
    )
    scores = HammingScores(rng.uniform(0, 0.5, size), geometric, rng.uniform(1, 3, size))
    everything, best = scores.all(), scores.top(k)
    expected = np.argsort(-everything, kind="stable")[:k]
    got = np.argsort(-best, kind="stable")[:k]
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_allclose(best[got], everything[expected], rtol=1e-12)
