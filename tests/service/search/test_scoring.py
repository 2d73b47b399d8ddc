"""tf-idf scoring over the inverted file, checked against dense vectors computed here with
the idf the index froze at its last `prepare`, and the in-memory snapshot it scores with."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import pytest

from viewfinder.indexer.weighting import WeightingOptions
from viewfinder.service.search.ranking import RankingQuery, rank
from viewfinder.service.search.scoring import (
    ImageWeights,
    Norm,
    QueryVector,
    Ranking,
    ScoringOptions,
    query_vector,
    score_postings,
    top_candidates,
)
from viewfinder.service.search.snapshot import IndexSnapshot, load_snapshot
from viewfinder.service.search.visual_index import entry_norms, freeze_weighting
from viewfinder.storage.catalogue import NewImage
from viewfinder.storage.index_store import IndexReader, IndexStore
from viewfinder.storage.inverted_file import Postings

NUM_WORDS = 60
NORMS = (Norm.L2, Norm.L1)
#: Words no image holds (`_random_words` draws words up to NUM_WORDS - 3).
UNUSED_WORDS = [NUM_WORDS - 2, NUM_WORDS - 1]
#: A stop list that removes words on a 14-image index: df above max(0.3 · 14, 1) = 4.2.
STOP_LIST = WeightingOptions(tf_power=0.5, stop_fraction=0.3, stop_min_df=1)


def _entry(image_id: str, words: Sequence[int] | np.ndarray, rng: np.random.Generator) -> NewImage:
    words = np.asarray(words, np.int32)
    keypoints = np.c_[
        rng.uniform(0, 320, words.size),
        rng.uniform(0, 240, words.size),
        np.full(words.size, 4.0),
        np.zeros(words.size),
    ].astype(np.float32)
    return NewImage(image_id=image_id, width=320, height=240, keypoints=keypoints, words=words)


def _random_words(rng: np.random.Generator, size: int, top: int = NUM_WORDS - 3) -> np.ndarray:
    """Zipf-like word use, so that df and tf vary, with repeats inside an image."""
    return np.minimum(rng.zipf(1.3, size) - 1, top).astype(np.int32)


def _random_entries(num: int, seed: int, prefix: str = "img") -> list[NewImage]:
    rng = np.random.default_rng(seed)
    return [
        _entry(f"{prefix}{i}", _random_words(rng, int(rng.integers(10, 80))), rng)
        for i in range(num)
    ]


class Index:
    """A small index of synthetic entries written through `IndexStore` with the norms
    `VisualIndex` gives them (`entry_norms`, `freeze_weighting`), and the same data as
    dense vectors for direct computation."""

    def __init__(
        self,
        path: Path,
        entries: Sequence[NewImage],
        weighting: WeightingOptions,
        prepare: bool = True,
    ) -> None:
        self.store = IndexStore(path)
        self.weighting = weighting
        self.entries: dict[str, NewImage] = {}
        self.add(entries[: len(entries) // 2])
        self.add(entries[len(entries) // 2 :])
        if prepare:
            self.prepare()

    def add(self, entries: Sequence[NewImage]) -> None:
        self.store.add_images(entries, entry_norms(entries, NUM_WORDS, self.weighting))
        self.entries.update({e.image_id: e for e in entries})

    def delete(self, image_id: str) -> None:
        assert self.store.delete_image(image_id)
        del self.entries[image_id]

    def prepare(self) -> None:
        """What `VisualIndex.prepare` does: freeze the idf, renormalise, compact."""
        freeze_weighting(self.store, NUM_WORDS, self.weighting)
        self.store.compact()

    def pk(self, image_id: str) -> int:
        record = self.store.get_image(image_id)
        assert record is not None
        return record.pk

    # -- direct computation ------------------------------------------------------------
    def idf(self) -> np.ndarray:
        """The stored frozen idf, or ones before the first prepare."""
        stored = self.store.stored_weighting()
        return np.ones(NUM_WORDS) if stored is None else stored.idf.astype(np.float64)

    def vector(self, words: Sequence[int] | np.ndarray) -> np.ndarray:
        counts = np.bincount(np.asarray(words, np.int64), minlength=NUM_WORDS).astype(np.float64)
        return counts**self.weighting.tf_power * self.idf()

    def direct_scores(
        self, query_words: Sequence[int] | np.ndarray, norm: Norm
    ) -> dict[str, float]:
        q = self.vector(query_words)
        out = {}
        for image_id, e in self.entries.items():
            d = self.vector(e.words)
            if norm is Norm.L2:
                denominator = np.linalg.norm(q) * np.linalg.norm(d)
                out[image_id] = float(q @ d / denominator) if denominator > 0 else 0.0
            else:
                q1, d1 = np.abs(q).sum(), np.abs(d).sum()
                out[image_id] = (
                    float(np.minimum(q / q1, d / d1).sum()) if q1 > 0 and d1 > 0 else 0.0
                )
        return out


def _rank(
    index: Index,
    query_words: Sequence[int] | np.ndarray,
    norm: Norm = Norm.L2,
    shortlist: int = 1000,
) -> Ranking:
    with index.store.read() as reader:
        return rank(
            reader,
            load_snapshot(reader, NUM_WORDS),
            RankingQuery(np.asarray(query_words, np.int32)),
            shortlist,
            index.weighting,
            ScoringOptions(norm),
        )


def _ranked(
    index: Index,
    query_words: Sequence[int] | np.ndarray,
    norm: Norm = Norm.L2,
    shortlist: int = 1000,
) -> dict[str, float]:
    """Image id → score of the ranking, best first (deleted records included, to catch them)."""
    ranking = _rank(index, query_words, norm, shortlist)
    ids = {r.pk: r.image_id for r in index.store.images_by_pk(ranking.pks.tolist()).values()}
    return {ids[int(pk)]: float(s) for pk, s in zip(ranking.pks, ranking.scores, strict=True)}


def _assert_scores_are_dense(
    index: Index, query_words: Sequence[int] | np.ndarray, norm: Norm
) -> dict[str, float]:
    expected = index.direct_scores(query_words, norm)
    got = _ranked(index, query_words, norm)
    assert set(got) == {k for k, v in expected.items() if v > 0}
    for image_id, score in got.items():
        assert score == pytest.approx(expected[image_id], rel=1e-9, abs=1e-12), image_id
    return got


WEIGHTINGS = {
    "sqrt-tf": WeightingOptions(tf_power=0.5),
    "tf": WeightingOptions(tf_power=1.0),
    "stop-list": STOP_LIST,
}


@pytest.fixture(params=list(WEIGHTINGS), ids=list(WEIGHTINGS))
def index(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Index]:
    """14 random images, added in two batches, then prepared."""
    index = Index(tmp_path / "index.sqlite", _random_entries(14, seed=1), WEIGHTINGS[request.param])
    yield index
    index.store.close()


# -- the frozen weighting -----------------------------------------------------------------------
def _expected_frozen_idf(index: Index) -> np.ndarray:
    df = np.zeros(NUM_WORDS)
    for e in index.entries.values():
        df += np.bincount(np.asarray(e.words, np.int64), minlength=NUM_WORDS) > 0
    n = len(index.entries)
    limit = max(index.weighting.stop_fraction * n, index.weighting.stop_min_df)
    with np.errstate(divide="ignore"):
        return np.where((df > 0) & (df <= limit), np.log(n / np.maximum(df, 1)), 0.0)


def test_prepare_freezes_ln_n_over_df_without_stop_words(index: Index) -> None:
    stored = index.store.stored_weighting()
    assert (
        stored is not None and stored.idf.dtype == np.float32 and stored.idf.shape == (NUM_WORDS,)
    )
    assert stored.num_images == len(index.entries)
    np.testing.assert_allclose(stored.idf, _expected_frozen_idf(index), rtol=1e-6, atol=1e-7)
    assert stored.idf[UNUSED_WORDS].tolist() == [0.0, 0.0]  # no image holds them


def test_the_frozen_idf_stays_until_the_next_prepare(index: Index) -> None:
    frozen = index.idf()
    index.add(_random_entries(5, seed=9, prefix="new"))
    index.delete("img0")
    np.testing.assert_array_equal(index.idf(), frozen)
    index.prepare()
    assert not np.array_equal(index.idf(), frozen)
    np.testing.assert_allclose(index.idf(), _expected_frozen_idf(index), rtol=1e-6, atol=1e-7)


# -- scores against dense vectors ---------------------------------------------------------------
def _add(index: Index) -> None:
    index.add(_random_entries(4, seed=2, prefix="new"))


def _replace(index: Index) -> None:
    rng = np.random.default_rng(5)
    index.add(
        [_entry("img6", _random_words(rng, 40), rng), _entry("img9", [3, 3, 20, 21, 22], rng)]
    )


def _delete(index: Index) -> None:
    index.delete("img4")
    index.delete("img7")


def _everything(index: Index) -> None:
    _add(index)
    _replace(index)
    _delete(index)


#: Changes after the fixture's prepare, then an optional new prepare.
SCENARIOS: dict[str, tuple[Callable[[Index], None], bool]] = {
    "prepared": (lambda index: None, False),
    "added-after-prepare": (_add, False),
    "replaced-after-prepare": (_replace, False),
    "deleted-after-prepare": (_delete, False),
    "all-after-prepare": (_everything, False),
    "all-then-prepared": (_everything, True),
}


@pytest.mark.parametrize("norm", NORMS, ids=[n.value for n in NORMS])
@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_scores_equal_a_direct_dense_computation(index: Index, scenario: str, norm: Norm) -> None:
    change, prepare = SCENARIOS[scenario]
    change(index)
    if prepare:
        index.prepare()
    rng = np.random.default_rng(7)
    queries = [
        index.entries[i].words for i in ("img3", "img6", "img9", "img12") if i in index.entries
    ]
    queries += [_random_words(rng, 50), [1, 2, 3, 3, 40, 41, 57]]
    queries += [e.words for i, e in index.entries.items() if i.startswith("new")]
    for words in queries:
        _assert_scores_are_dense(index, words, norm)
    got = _assert_scores_are_dense(index, index.entries["img3"].words, norm)
    assert next(iter(got)) == "img3" and got["img3"] == pytest.approx(1.0)


@pytest.mark.parametrize("norm", NORMS, ids=[n.value for n in NORMS])
def test_scores_before_the_first_prepare_weigh_every_word_alike(tmp_path: Path, norm: Norm) -> None:
    index = Index(tmp_path / "index.sqlite", _random_entries(14, seed=1), STOP_LIST, prepare=False)
    assert index.store.stored_weighting() is None
    np.testing.assert_array_equal(index.idf(), np.ones(NUM_WORDS))
    _everything(index)
    for image_id in ("img3", "img6", "new1"):
        got = _assert_scores_are_dense(index, index.entries[image_id].words, norm)
        assert got[image_id] == pytest.approx(1.0)
    index.store.close()


@pytest.mark.parametrize("norm", NORMS, ids=[n.value for n in NORMS])
def test_a_self_query_scores_one_with_the_stop_list_on(tmp_path: Path, norm: Norm) -> None:
    """The stop list is part of the frozen idf, so an image and a query of its own words are
    weighted alike: before the next prepare too, for images added or replaced after it."""
    index = Index(tmp_path / "index.sqlite", _random_entries(14, seed=1), STOP_LIST)
    idf = index.idf()
    in_use = np.unique(np.concatenate([e.words for e in index.entries.values()]))
    stopped = in_use[idf[in_use] == 0]
    assert stopped.size >= 3  # the stop list removes words that images hold
    for word in stopped:  # each of them because it is too frequent
        assert sum(word in e.words for e in index.entries.values()) > 0.3 * len(index.entries)
    _add(index)
    _replace(index)
    with index.store.read() as reader:
        snapshot = load_snapshot(reader, NUM_WORDS)
    for image_id, entry in index.entries.items():
        assert snapshot.norms(norm is Norm.L1)[index.pk(image_id)] > 0, (
            image_id
        )  # not all stop words
        got = _ranked(index, entry.words, norm)
        assert got[image_id] == pytest.approx(1.0, abs=1e-6), image_id
        assert max(got.values()) <= 1.0 + 1e-6
    index.store.close()


def test_frequent_words_are_skipped(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    # Word 1 is in 3 of 4 images, word 2 only in image "d".
    entries = [
        _entry("a", [1, 10], rng),
        _entry("b", [1, 11], rng),
        _entry("c", [1, 12], rng),
        _entry("d", [2, 13], rng),
    ]
    plain = Index(tmp_path / "plain.sqlite", entries, WeightingOptions())
    assert set(_ranked(plain, [1])) == {"a", "b", "c"}  # without a stop list
    stop = Index(
        tmp_path / "stop.sqlite", entries, WeightingOptions(stop_fraction=0.5, stop_min_df=0)
    )
    assert stop.idf()[1] == 0.0 and stop.idf()[2] > 0  # limit: 2 images
    ranking = _rank(stop, [1])
    assert ranking.pks.size == 0 and ranking.num_postings == 0  # its postings are not even read
    # With the frequent word skipped, only the informative one scores, as if it were alone.
    assert _ranked(stop, [1, 2]) == pytest.approx(_ranked(stop, [2]))
    assert list(_ranked(stop, [1, 2])) == ["d"]
    assert _rank(stop, [1, 2]).num_postings == 1
    plain.store.close()
    stop.store.close()


# -- index changes ------------------------------------------------------------------------------
def test_deleted_images_are_never_scored(index: Index) -> None:
    target = index.entries["img4"].words
    assert next(iter(_ranked(index, target))) == "img4"
    index.delete("img4")
    for norm in NORMS:
        assert "img4" not in _ranked(index, target, norm)  # postings still hold it until compaction
    index.prepare()
    for norm in NORMS:
        assert "img4" not in _ranked(index, target, norm)
        _assert_scores_are_dense(index, target, norm)


def test_a_replaced_image_is_scored_only_in_its_new_version(index: Index) -> None:
    old_words = index.entries["img6"].words
    new_words = [44, 45, 46, 46, 3]
    old_pk = index.pk("img6")
    index.add([_entry("img6", new_words, np.random.default_rng(3))])
    assert index.pk("img6") != old_pk
    for norm in NORMS:
        ranking = _rank(index, old_words, norm)
        assert old_pk not in ranking.pks.tolist()
        got = _assert_scores_are_dense(index, old_words, norm)  # img6 scored as its new words
        assert "img6" not in got or got["img6"] < 0.5
        assert next(iter(_ranked(index, new_words, norm))) == "img6"


def test_an_image_added_after_prepare_is_normalised_with_the_frozen_idf(index: Index) -> None:
    new = _entry("new", [1, 1, 2, 30, 31, UNUSED_WORDS[0]], np.random.default_rng(4))
    index.add([new])
    stored = index.store.stored_weighting()
    assert stored is not None
    d = index.vector(new.words)
    rows = index.store.image_rows(after_pk=index.pk("new") - 1)
    assert rows.norm_l1[0] == pytest.approx(np.abs(d).sum()) and rows.norm_l2[0] == pytest.approx(
        np.linalg.norm(d)
    )
    assert next(iter(_ranked(index, new.words))) == "new"


# -- ranking ------------------------------------------------------------------------------------
def test_the_ranking_is_sorted_with_ties_by_pk(index: Index) -> None:
    ranking = _rank(index, index.entries["img0"].words, shortlist=100)
    assert isinstance(ranking, Ranking)
    scores = ranking.scores
    assert np.all(np.diff(scores) <= 0)
    for a in range(len(scores) - 1):
        if scores[a] == scores[a + 1]:
            assert ranking.pks[a] < ranking.pks[a + 1]
    assert ranking.pks.dtype == np.int64 and np.all(scores > 0)


def test_equal_images_tie_and_are_ordered_by_pk(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    entries = [
        _entry("c", [6, 7], rng),
        _entry("a", [1, 2, 3], rng),
        _entry("b", [4, 5], rng),
        _entry("d", [1, 2, 3], rng),
    ]
    index = Index(tmp_path / "index.sqlite", entries, WeightingOptions())
    got = _ranked(index, [1, 2, 3])
    assert list(got) == ["a", "d"] and got["a"] == pytest.approx(got["d"])
    assert index.pk("a") < index.pk("d")
    index.store.close()


def test_top_candidates_breaks_ties_by_pk_and_skips_zero_scores() -> None:
    scores = np.array([0.0, 0.5, 0.9, 0.5, 0.0, 0.5, 0.1])
    ranking = top_candidates(scores, 4, num_postings=11)
    assert ranking.pks.tolist() == [2, 1, 3, 5] and ranking.scores.tolist() == [0.9, 0.5, 0.5, 0.5]
    assert ranking.num_postings == 11
    assert top_candidates(scores, 100, 0).pks.tolist() == [2, 1, 3, 5, 6]
    assert (
        top_candidates(np.zeros(5), 3, 7).pks.size == 0
        and top_candidates(np.zeros(5), 3, 7).num_postings == 7
    )


def test_the_images_tied_at_the_cut_are_the_lowest_pks() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        scores = rng.integers(1, 4, 5000).astype(float)  # many ties at every score
        k = int(rng.integers(1, 200))
        order = np.lexsort((np.arange(scores.size), -scores))[:k]
        assert top_candidates(scores, k, 0).pks.tolist() == order.tolist()


def test_shortlist_limits_the_candidates(index: Index) -> None:
    full = _ranked(index, index.entries["img5"].words)
    top = _ranked(index, index.entries["img5"].words, shortlist=3)
    assert len(full) > 3 and list(top) == list(full)[:3]


def test_num_postings_is_the_summed_posting_length(index: Index) -> None:
    index.add(_random_entries(3, seed=8, prefix="new"))  # a second posting segment
    assert index.store.num_segments() > 1
    words = np.unique(index.entries["img2"].words)
    weighted = words[index.idf()[words] > 0]
    assert weighted.size > 0
    if index.weighting == STOP_LIST:
        assert weighted.size < words.size  # the stop words' postings are not read
    ranking = _rank(index, words, shortlist=100)
    # One posting per image and word, whatever the segments: only the weighted words are read.
    assert ranking.num_postings == int(index.store.document_frequencies(weighted).sum())


# -- edge cases ---------------------------------------------------------------------------------
def test_empty_and_unknown_queries_return_nothing(index: Index, tmp_path: Path) -> None:
    unprepared = Index(
        tmp_path / "unprepared.sqlite", _random_entries(6, seed=3), index.weighting, prepare=False
    )
    for store in (index, unprepared):  # unknown words weigh 0 once prepared, 1 before
        for words in ([], UNUSED_WORDS):
            ranking = _rank(store, words)
            assert ranking.pks.size == 0 and ranking.scores.size == 0 and ranking.num_postings == 0
    unprepared.store.close()


def test_an_empty_index_returns_nothing(tmp_path: Path) -> None:
    store = IndexStore(tmp_path / "index.sqlite")
    for _prepared in (False, True):
        with store.read() as reader:
            snapshot = load_snapshot(reader, NUM_WORDS)
            assert snapshot.num_alive == 0
            ranking = rank(
                reader,
                snapshot,
                RankingQuery(np.array([1, 2, 3], np.int32)),
                10,
                WeightingOptions(),
            )
        assert ranking.pks.size == 0
        freeze_weighting(store, NUM_WORDS, WeightingOptions())
    store.close()


def test_unknown_norm_is_refused(index: Index) -> None:
    with pytest.raises(ValueError):
        Norm("cosine")
    query = query_vector(np.array([1, 2], np.int32), np.ones(NUM_WORDS), index.weighting, Norm.L2)
    with pytest.raises(ValueError):
        score_postings(
            query,
            Postings(np.zeros(1, np.int64), np.ones(1, np.int64), np.ones(1, np.int64)),
            ImageWeights(np.ones(2), np.ones(2, bool)),
            index.weighting,
            "cosine",
        )
    with pytest.raises(ValueError):
        _rank(index, index.entries["img0"].words, "l3")


def test_query_vector_drops_words_of_weight_zero() -> None:
    idf = np.zeros(NUM_WORDS)
    idf[[3, 5]] = [2.0, 1.0]
    query = query_vector(
        np.array([3, 3, 3, 3, 5, 7, 7], np.int32), idf, WeightingOptions(tf_power=0.5), Norm.L2
    )
    assert isinstance(query, QueryVector)
    assert query.words.tolist() == [3, 5] and query.idf.tolist() == [2.0, 1.0]
    np.testing.assert_allclose(query.weights, np.array([4.0, 1.0]) / np.sqrt(17.0))
    l1 = query_vector(
        np.array([3, 3, 3, 3, 5, 7, 7], np.int32), idf, WeightingOptions(tf_power=0.5), Norm.L1
    )
    np.testing.assert_allclose(l1.weights, [0.8, 0.2])
    empty = query_vector(np.array([7, 7], np.int32), idf, WeightingOptions(), Norm.L2)
    assert empty.words.size == empty.weights.size == 0


# -- the snapshot -------------------------------------------------------------------------------
def _snapshot(index: Index, previous: IndexSnapshot | None = None) -> IndexSnapshot:
    with index.store.read() as reader:
        return load_snapshot(reader, NUM_WORDS, previous)


def _assert_same_state(a: IndexSnapshot, b: IndexSnapshot) -> None:
    assert (a.generation, a.epoch) == (b.generation, b.epoch)
    np.testing.assert_array_equal(a.idf, b.idf)
    size = max(a.alive.size, b.alive.size)
    for x, y in ((a.alive, b.alive), (a.norm_l1, b.norm_l1), (a.norm_l2, b.norm_l2)):
        np.testing.assert_array_equal(np.pad(x, (0, size - x.size)), np.pad(y, (0, size - y.size)))


def test_a_snapshot_holds_the_stored_state_read_only(index: Index) -> None:
    snapshot = _snapshot(index)
    rows = index.store.image_rows()
    assert snapshot.generation == index.store.generation() and snapshot.epoch == index.store.epoch()
    np.testing.assert_array_equal(snapshot.norm_l1[rows.pks], rows.norm_l1)
    np.testing.assert_array_equal(snapshot.norm_l2[rows.pks], rows.norm_l2)
    assert snapshot.num_alive == len(index.entries) and not snapshot.alive[0]
    np.testing.assert_array_equal(snapshot.idf, index.store.stored_weighting().idf)
    for array in (snapshot.idf, snapshot.norm_l1, snapshot.norm_l2, snapshot.alive):
        assert not array.flags.writeable
        with pytest.raises(ValueError):
            array[0] = 1


def test_a_snapshot_follows_new_images_and_deletions(
    index: Index, monkeypatch: pytest.MonkeyPatch
) -> None:
    before = _snapshot(index)
    old_pk = index.pk("img2")
    index.add([_entry("new", [50, 51, 52], np.random.default_rng(4))])
    index.delete("img2")
    seen: list[int] = []
    original = IndexReader.image_rows

    def spy(reader: IndexReader, after_pk: int = 0):  # noqa: ANN202
        seen.append(after_pk)
        return original(reader, after_pk)

    monkeypatch.setattr(IndexReader, "image_rows", spy)
    after = _snapshot(index, before)
    assert seen == [before.alive.size - 1]  # only the images added since are read
    assert after.alive[index.pk("new")] and not after.alive[0]
    assert before.alive[old_pk] and not after.alive[old_pk]  # the old snapshot is untouched
    assert after.num_alive == before.num_alive
    _assert_same_state(after, _snapshot(index))  # incremental = loaded afresh


def test_a_snapshot_is_reused_when_nothing_changed(
    index: Index, monkeypatch: pytest.MonkeyPatch
) -> None:
    snapshot = _snapshot(index)
    monkeypatch.setattr(IndexReader, "image_rows", lambda *a, **k: pytest.fail("read again"))
    assert _snapshot(index, snapshot) is snapshot


def test_a_snapshot_reloads_everything_after_a_prepare(index: Index) -> None:
    before = _snapshot(index)
    pk = index.pk("img1")
    index.add(_random_entries(6, seed=11, prefix="more"))
    index.delete("img0")
    index.prepare()  # new idf, renormalised, deleted rows purged: a new epoch
    after = _snapshot(index, before)
    assert after.epoch > before.epoch and after.norm_l2[pk] != before.norm_l2[pk]
    _assert_same_state(after, _snapshot(index))
    np.testing.assert_array_equal(after.idf, index.store.stored_weighting().idf)


def test_a_snapshot_of_an_unprepared_index_weighs_words_alike(tmp_path: Path) -> None:
    index = Index(
        tmp_path / "index.sqlite", _random_entries(4, seed=1), WeightingOptions(), prepare=False
    )
    snapshot = _snapshot(index)
    assert snapshot.weighting is None and snapshot.idf.dtype == np.float32
    np.testing.assert_array_equal(snapshot.idf, np.ones(NUM_WORDS, np.float32))
    index.prepare()
    with index.store.read() as reader, pytest.raises(ValueError):
        load_snapshot(reader, NUM_WORDS + 1)  # a stored idf of another vocabulary size
    index.store.close()
