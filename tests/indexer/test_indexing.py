"""`Indexer` and the entry helpers: add, replace, delete, norms, renormalise, prepare."""

from __future__ import annotations

import numpy as np
import pytest

from indexer.decode import ImageDecodeError
from indexer.features import extract_features
from indexer.indexing import (Indexer, IndexingOptions, entry_from_features, entry_norms, load_tree,
                              prepare_entry, renormalise, save_tree)
from indexer.weighting import WeightingOptions, bag_of_words
from storage.index_store import IndexStore, IndexStoreError

NO_THUMBS = IndexingOptions(thumbnails=False)


@pytest.fixture
def store(tmp_path, small_tree):
    s = IndexStore(tmp_path / "index.sqlite")
    save_tree(s, small_tree)
    yield s
    s.close()


def _direct_norms(store: IndexStore, num_words: int, weighting: WeightingOptions) -> dict[int, tuple[float, float]]:
    """Norms of every live image computed from scratch: df by counting, idf = ln(N/df)."""
    words_of = dict(store.iter_image_words())
    df = np.zeros(num_words)
    for words in words_of.values():
        df[np.unique(words)] += 1
    n = len(words_of)
    out = {}
    for pk, words in words_of.items():
        counts = np.bincount(words, minlength=num_words).astype(float)
        with np.errstate(divide="ignore"):
            word_idf = np.where(df > 0, np.log(n / np.maximum(df, 1)), 0.0)
        v = counts ** weighting.tf_power * word_idf
        out[pk] = (float(np.abs(v).sum()), float(np.sqrt((v * v).sum())))
    return out


def _stored_norms(store: IndexStore) -> dict[int, tuple[float, float]]:
    pks, l1, l2, deleted = store.image_norms()
    return {int(p): (float(a), float(b)) for p, a, b, d in zip(pks, l1, l2, deleted) if not d}


def _assert_norms_equal(got: dict, expected: dict) -> None:
    assert set(got) == set(expected)
    for pk in expected:
        assert got[pk] == pytest.approx(expected[pk], rel=1e-9, abs=1e-12), pk


def test_tree_round_trips_through_the_store(store, small_tree):
    tree = load_tree(store)
    np.testing.assert_array_equal(tree.centers, small_tree.centers)
    assert tree.num_words == small_tree.num_words and tree.options == small_tree.options
    artifact = store.load_vocabulary()
    assert artifact.num_words == small_tree.num_words and artifact.params["branching"] == 4


def test_load_tree_of_an_index_without_vocabulary(tmp_path):
    assert load_tree(IndexStore(tmp_path / "empty.sqlite")) is None


def test_indexer_needs_a_vocabulary(tmp_path):
    with pytest.raises(IndexStoreError):
        Indexer(IndexStore(tmp_path / "empty.sqlite"))


def test_weighting_is_fixed_when_the_index_is_first_used(store):
    Indexer(store, NO_THUMBS, WeightingOptions(tf_power=1.0))
    assert WeightingOptions.from_json(store.get_meta("weighting")) == WeightingOptions(tf_power=1.0)
    later = Indexer(store, NO_THUMBS, WeightingOptions(tf_power=0.25))
    assert later.weighting == WeightingOptions(tf_power=1.0)


def test_prepare_entry_quantises_the_features(scene_pngs, small_tree):
    entry = prepare_entry("a.png", scene_pngs[0], small_tree, IndexingOptions(), source_path="/x/a.png",
                          metadata={"k": 1})
    features = extract_features(scene_pngs[0])
    np.testing.assert_array_equal(entry.keypoints, features.keypoints)
    np.testing.assert_array_equal(entry.words, small_tree.quantize(features.descriptors))
    assert (entry.width, entry.height) == (320, 240)
    assert entry.source_path == "/x/a.png" and entry.metadata == {"k": 1}
    assert entry.thumbnail_jpeg[:2] == b"\xff\xd8"
    assert prepare_entry("a.png", scene_pngs[0], small_tree, NO_THUMBS).thumbnail_jpeg is None


def test_prepare_entry_of_bad_bytes(small_tree):
    with pytest.raises(ImageDecodeError):
        prepare_entry("bad", b"garbage", small_tree)


def test_add_bytes_indexes_one_image(store, scene_pngs):
    indexer = Indexer(store)
    entry = indexer.add_bytes("one", scene_pngs[0], metadata={"title": "t"}, source_path="/p")
    record = store.get_image("one")
    assert record.num_features == len(entry.words) > 0 and record.metadata == {"title": "t"}
    assert record.source_path == "/p" and store.thumbnail("one")[:2] == b"\xff\xd8"
    (geometry, words), = store.keypoints([record.pk]).values()
    np.testing.assert_array_equal(words, entry.words)


def test_add_replace_delete(store, scene_pngs, small_tree):
    indexer = Indexer(store, NO_THUMBS)
    indexer.add_entries([prepare_entry(f"img{i}", scene_pngs[i], small_tree, NO_THUMBS) for i in range(4)])
    assert store.count_images() == 4
    replaced = indexer.add_bytes("img1", scene_pngs[5])
    assert store.count_images() == 4
    assert store.get_image("img1").num_features == len(replaced.words)
    assert indexer.delete("img2") is True and indexer.delete("img2") is False
    assert store.live_image_ids() == {"img0", "img1", "img3"}
    # df now counts img0, img3 and the replacement of img1.
    df = store.all_document_frequencies(small_tree.num_words)
    expected = np.zeros(small_tree.num_words, np.int64)
    for _, words in store.iter_image_words():
        expected[np.unique(words)] += 1
    np.testing.assert_array_equal(df, expected)


def test_entry_norms_use_current_df_plus_the_batch(store, scene_pngs, small_tree):
    weighting = WeightingOptions(tf_power=0.5)
    indexer = Indexer(store, NO_THUMBS, weighting)
    first = [prepare_entry(f"a{i}", scene_pngs[i], small_tree, NO_THUMBS) for i in range(3)]
    indexer.add_entries(first)
    batch = [prepare_entry(f"b{i}", scene_pngs[i + 3], small_tree, NO_THUMBS) for i in range(2)]
    norms = entry_norms(store, batch, weighting)
    # Direct: N = 3 + 2 images; df over all five.
    every = first + batch
    df = np.zeros(small_tree.num_words)
    for e in every:
        df[np.unique(e.words)] += 1
    word_idf = np.where(df > 0, np.log(5 / np.maximum(df, 1)), 0.0)
    for entry, (l1, l2) in zip(batch, norms):
        words, tf = bag_of_words(entry.words)
        v = tf ** 0.5 * word_idf[words]
        assert l1 == pytest.approx(np.abs(v).sum()) and l2 == pytest.approx(np.linalg.norm(v))
    assert entry_norms(store, [], weighting) == []


def test_a_single_image_has_zero_norms_in_an_empty_index(store, scene_pngs, small_tree):
    entry = prepare_entry("only", scene_pngs[0], small_tree, NO_THUMBS)
    assert entry_norms(store, [entry], WeightingOptions()) == [(0.0, 0.0)]  # every idf = ln 1


@pytest.mark.parametrize("power", [1.0, 0.5])
def test_norms_after_renormalise_equal_a_direct_computation(store, scene_pngs, small_tree, power):
    indexer = Indexer(store, NO_THUMBS, WeightingOptions(tf_power=power))
    indexer.add_entries([prepare_entry(f"img{i}", scene_pngs[i], small_tree, NO_THUMBS) for i in range(3)])
    indexer.add_entries([prepare_entry(f"img{i}", scene_pngs[i], small_tree, NO_THUMBS) for i in range(3, 6)])
    indexer.add_bytes("img0", scene_pngs[7])  # replace
    indexer.delete("img4")
    expected = _direct_norms(store, small_tree.num_words, indexer.weighting)
    stale = _stored_norms(store)
    assert any(abs(stale[pk][1] - expected[pk][1]) > 1e-6 for pk in expected)  # incremental norms are stale …
    indexer.renormalise()
    _assert_norms_equal(_stored_norms(store), expected)  # … until renormalised
    assert store.get_meta("norms_generation") == str(store.generation())


def test_module_level_renormalise_of_an_empty_index(store):
    renormalise(store, 64, WeightingOptions())
    assert store.image_norms()[0].size == 0


def test_prepare_renormalises_and_compacts(store, scene_pngs, small_tree):
    indexer = Indexer(store, NO_THUMBS)
    for i in range(4):
        indexer.add_entries([prepare_entry(f"img{i}", scene_pngs[i], small_tree, NO_THUMBS)])
    indexer.delete("img1")
    assert store.num_segments() == 4
    indexer.prepare()
    assert store.num_segments() == 1
    _assert_norms_equal(_stored_norms(store), _direct_norms(store, small_tree.num_words, indexer.weighting))
    # Deleted images' postings are gone.
    word_index, pks, _ = store.read_postings(np.arange(small_tree.num_words))
    assert set(pks.tolist()) == {store.get_image(f"img{i}").pk for i in (0, 2, 3)}


def test_entry_from_features(scene_pngs, small_tree):
    features = extract_features(scene_pngs[2])
    entry = entry_from_features("x", features, small_tree, thumbnail_jpeg=b"jpg")
    assert entry.words.dtype == np.int32 and len(entry.words) == features.num_features
    assert entry.metadata == {} and entry.thumbnail_jpeg == b"jpg"
