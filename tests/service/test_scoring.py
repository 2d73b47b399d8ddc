"""tf-idf scoring over the inverted file, checked against dense vectors computed here."""

from __future__ import annotations

import numpy as np
import pytest

from indexer.indexing import entry_norms, renormalise
from indexer.weighting import WeightingOptions
from service.scoring import ImageTable, Ranking, ScoringOptions, rank, score_postings, stop_mask
from storage.catalogue import NewImage
from storage.index_store import IndexStore

NUM_WORDS = 60
NO_STOP = ScoringOptions(stop_fraction=1.0, stop_min_df=10**9)


def _entry(image_id: str, words, rng: np.random.Generator) -> NewImage:
    words = np.asarray(words, np.int32)
    keypoints = np.c_[rng.uniform(0, 320, words.size), rng.uniform(0, 240, words.size),
                      np.full(words.size, 4.0), np.zeros(words.size)].astype(np.float32)
    return NewImage(image_id=image_id, width=320, height=240, keypoints=keypoints, words=words)


def _random_entries(num: int, seed: int) -> list[NewImage]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(num):
        # Zipf-like word use so that df and tf vary, with repeats inside an image.
        words = np.minimum(rng.zipf(1.3, rng.integers(10, 80)) - 1, NUM_WORDS - 1)
        out.append(_entry(f"img{i}", words, rng))
    return out


class Index:
    """A small index of synthetic entries with norms kept exact, and the same data as
    dense vectors for direct computation."""

    def __init__(self, path, entries, weighting: WeightingOptions) -> None:
        self.store = IndexStore(path)
        self.weighting = weighting
        self.entries: dict[str, NewImage] = {}
        self.add(entries[: len(entries) // 2])
        self.add(entries[len(entries) // 2:])

    def add(self, entries) -> None:
        self.store.add_images(entries, entry_norms(self.store, entries, self.weighting))
        self.entries.update({e.image_id: e for e in entries})
        renormalise(self.store, NUM_WORDS, self.weighting)

    def delete(self, image_id: str) -> None:
        self.store.delete_image(image_id)
        del self.entries[image_id]
        renormalise(self.store, NUM_WORDS, self.weighting)

    def pk(self, image_id: str) -> int:
        return self.store.get_image(image_id).pk

    # -- direct computation ------------------------------------------------------------
    def counts(self, words) -> np.ndarray:
        return np.bincount(np.asarray(words, np.int64), minlength=NUM_WORDS).astype(np.float64)

    def idf(self) -> np.ndarray:
        df = np.zeros(NUM_WORDS)
        for e in self.entries.values():
            df += self.counts(e.words) > 0
        n = len(self.entries)
        with np.errstate(divide="ignore"):
            return np.where(df > 0, np.log(n / np.maximum(df, 1)), 0.0)

    def vector(self, words) -> np.ndarray:
        return self.counts(words) ** self.weighting.tf_power * self.idf()

    def direct_scores(self, query_words, norm: str) -> dict[str, float]:
        q = self.vector(query_words)
        out = {}
        for image_id, e in self.entries.items():
            d = self.vector(e.words)
            if norm == "l2":
                out[image_id] = float(q @ d / (np.linalg.norm(q) * np.linalg.norm(d)))
            else:
                out[image_id] = float(np.minimum(q / np.abs(q).sum(), d / np.abs(d).sum()).sum())
        return out


def _ranked(index: Index, query_words, options: ScoringOptions = NO_STOP, shortlist: int = 1000
            ) -> dict[str, float]:
    table = ImageTable(index.store)
    ranking = rank(index.store, table, np.asarray(query_words, np.int32), shortlist, index.weighting, options)
    ids = {r.pk: r.image_id for r in index.store.images_by_pk(ranking.pks.tolist()).values()}
    return {ids[int(pk)]: float(s) for pk, s in zip(ranking.pks, ranking.scores)}


@pytest.fixture(params=[0.5, 1.0], ids=["sqrt-tf", "tf"])
def index(request, tmp_path) -> Index:
    index = Index(tmp_path / "index.sqlite", _random_entries(14, seed=1), WeightingOptions(tf_power=request.param))
    yield index
    index.store.close()


@pytest.mark.parametrize("norm", ["l2", "l1"])
@pytest.mark.parametrize("query", ["db-image", "random"])
def test_scores_equal_a_direct_dense_computation(index, norm, query):
    rng = np.random.default_rng(7)
    words = (index.entries["img3"].words if query == "db-image"
             else np.minimum(rng.zipf(1.3, 50) - 1, NUM_WORDS - 1))
    expected = index.direct_scores(words, norm)
    got = _ranked(index, words, ScoringOptions(norm=norm, stop_fraction=1.0, stop_min_df=10**9))
    assert set(got) == {k for k, v in expected.items() if v > 0}
    for image_id, score in got.items():
        assert score == pytest.approx(expected[image_id], rel=1e-9, abs=1e-12), image_id
    if query == "db-image":
        assert next(iter(got)) == "img3" and got["img3"] == pytest.approx(1.0)


def test_the_ranking_is_sorted_with_ties_by_pk(index):
    ranking = rank(index.store, ImageTable(index.store), index.entries["img0"].words, 100, index.weighting, NO_STOP)
    assert isinstance(ranking, Ranking)
    scores = ranking.scores
    assert np.all(np.diff(scores) <= 0)
    for a in range(len(scores) - 1):
        if scores[a] == scores[a + 1]:
            assert ranking.pks[a] < ranking.pks[a + 1]
    assert ranking.pks.dtype == np.int64 and np.all(scores > 0)


def test_equal_images_tie_and_are_ordered_by_pk(tmp_path):
    rng = np.random.default_rng(0)
    entries = [_entry("a", [1, 2, 3], rng), _entry("b", [4, 5], rng), _entry("c", [1, 2, 3], rng),
               _entry("d", [6, 7], rng)]
    index = Index(tmp_path / "index.sqlite", entries, WeightingOptions())
    got = _ranked(index, [1, 2, 3])
    assert list(got) == ["a", "c"] and got["a"] == pytest.approx(got["c"])


def test_shortlist_limits_the_candidates(index):
    full = _ranked(index, index.entries["img5"].words)
    top = _ranked(index, index.entries["img5"].words, shortlist=3)
    assert list(top) == list(full)[:3]


def test_num_postings_is_the_summed_posting_length(index):
    words = np.unique(index.entries["img2"].words)
    ranking = rank(index.store, ImageTable(index.store), words, 100, index.weighting, NO_STOP)
    df = index.store.document_frequencies(words)
    assert ranking.num_postings == int(df.sum())  # compacted or not, one posting per image and word


def test_deleted_images_are_never_scored(index):
    target = index.entries["img4"].words
    assert next(iter(_ranked(index, target))) == "img4"
    index.delete("img4")
    assert "img4" not in _ranked(index, target)  # postings still hold it until compaction
    index.store.compact()
    assert "img4" not in _ranked(index, target)
    for norm in ("l1", "l2"):
        assert "img4" not in _ranked(index, target, ScoringOptions(norm=norm, stop_fraction=1.0, stop_min_df=10**9))


def test_a_replaced_image_is_scored_only_in_its_new_version(index):
    old_words = index.entries["img6"].words
    rng = np.random.default_rng(3)
    index.add([_entry("img6", [57, 58, 59, 59], rng)])
    got = _ranked(index, old_words)
    assert "img6" not in got or got["img6"] < 0.5
    assert next(iter(_ranked(index, [57, 58, 59, 59]))) == "img6"
    expected = index.direct_scores(old_words, "l2")
    for image_id, score in got.items():
        assert score == pytest.approx(expected[image_id])


def test_a_table_follows_new_images_and_deletions(index):
    table = ImageTable(index.store)
    table.refresh()
    alive_before = table.num_alive
    rng = np.random.default_rng(4)
    index.store.add_images([_entry("new", [50, 51, 52], rng)], [(1.0, 1.0)])
    new_pk = index.pk("new")
    ranking = rank(index.store, table, np.array([50, 51, 52]), 10, index.weighting, NO_STOP)
    assert new_pk in ranking.pks.tolist()
    assert table.num_alive == alive_before + 1
    index.store.delete_image("new")
    ranking = rank(index.store, table, np.array([50, 51, 52]), 10, index.weighting, NO_STOP)
    assert new_pk not in ranking.pks.tolist() and not table.alive[new_pk]
    assert table.num_alive == alive_before


def test_a_table_refresh_is_skipped_when_nothing_changed(index, monkeypatch):
    table = ImageTable(index.store)
    table.refresh()
    calls = []
    monkeypatch.setattr(index.store, "image_norms", lambda *a, **k: calls.append(1))
    table.refresh()
    assert calls == []


def test_a_table_reloads_norms_after_renormalisation(index):
    table = ImageTable(index.store)
    table.refresh()
    pk = index.pk("img1")
    before = table.norm_l2[pk]
    index.add([_entry(f"more{i}", [1, 2, 3, 40 + i], np.random.default_rng(i)) for i in range(3)])  # renormalises
    table.refresh()
    pks, _, l2, _ = index.store.image_norms()
    assert table.norm_l2[pk] == pytest.approx(l2[pks.tolist().index(pk)]) != before


# -- stop list ----------------------------------------------------------------------------------
def test_stop_mask_rule():
    options = ScoringOptions(stop_fraction=0.1, stop_min_df=5)
    df = np.array([0, 1, 5, 6, 10, 11, 50])
    # 100 images: limit = max(10, 5) = 10
    assert stop_mask(df, 100, options).tolist() == [False, True, True, True, True, False, False]
    # 20 images: limit = max(2, 5) = 5
    assert stop_mask(df, 20, options).tolist() == [False, True, True, False, False, False, False]


def test_default_stop_list_is_off_on_small_indexes():
    df = np.array([1, 50, 100, 101])
    assert stop_mask(df, 1000, ScoringOptions()).tolist() == [True, True, True, False]
    assert stop_mask(df, 10_000, ScoringOptions()).tolist() == [True, True, True, True]  # 5 % = 500


def test_frequent_words_are_skipped(tmp_path):
    rng = np.random.default_rng(0)
    # Word 1 is in 3 of 4 images, word 2 only in image "d".
    entries = [_entry("a", [1, 10], rng), _entry("b", [1, 11], rng), _entry("c", [1, 12], rng),
               _entry("d", [2, 13], rng)]
    index = Index(tmp_path / "index.sqlite", entries, WeightingOptions())
    stop = ScoringOptions(stop_fraction=0.5, stop_min_df=0)  # limit 2 images
    assert set(_ranked(index, [1])) == {"a", "b", "c"}  # without a stop list
    assert _ranked(index, [1], stop) == {}
    ranking = rank(index.store, ImageTable(index.store), np.array([1]), 10, index.weighting, stop)
    assert ranking.pks.size == 0 and ranking.num_postings == 0
    # With the frequent word skipped, only the informative one scores, as if it were alone.
    assert _ranked(index, [1, 2], stop) == pytest.approx(_ranked(index, [2], stop))
    assert list(_ranked(index, [1, 2], stop)) == ["d"]


# -- edge cases ---------------------------------------------------------------------------------
def test_empty_and_unknown_queries_return_nothing(index):
    for words in ([], [NUM_WORDS + 5, NUM_WORDS + 6]):
        ranking = rank(index.store, ImageTable(index.store), np.array(words, np.int32), 10, index.weighting)
        assert ranking.pks.size == 0 and ranking.scores.size == 0


def test_an_empty_index_returns_nothing(tmp_path):
    store = IndexStore(tmp_path / "index.sqlite")
    ranking = rank(store, ImageTable(store), np.array([1, 2, 3]), 10, WeightingOptions())
    assert ranking.pks.size == 0


def test_unknown_norm_is_refused(index):
    table = ImageTable(index.store)
    table.refresh()
    with pytest.raises(ValueError):
        score_postings(np.ones(1), np.ones(1), np.zeros(1, np.int32), np.array([1], np.int32),
                       np.ones(1, np.uint16), table, index.weighting, "cosine")
    with pytest.raises(ValueError):
        rank(index.store, table, index.entries["img0"].words, 10, index.weighting, ScoringOptions(norm="l3"))
