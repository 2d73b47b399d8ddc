"""Index entries and the index lifecycle: `prepare_entry`, `IndexSettings`, and the
`VisualIndex` that records settings, adds, replaces, deletes and freezes the weighting."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest
from sqlalchemy import func, select
from synthetic_scenes import encode_png

from viewfinder.indexer.decode import DecodeOptions, ImageDecodeError
from viewfinder.indexer.descriptor_code import DescriptorCodeOptions, train_descriptor_code
from viewfinder.indexer.features import FeatureOptions, extract_features
from viewfinder.indexer.indexing import (
    IndexingOptions,
    IndexSettings,
    entry_from_features,
    prepare_entry,
)
from viewfinder.indexer.weighting import WeightingOptions, image_norms
from viewfinder.service.search.index_front import NoFeaturesError
from viewfinder.service.search.visual_index import (
    AddOutcome,
    PrepareSummary,
    VisualIndex,
    entry_norms,
)
from viewfinder.storage.index_store import IndexStore, IndexStoreError
from viewfinder.storage.schema import images, keypoints, thumbnails

NO_THUMBS = IndexingOptions(thumbnails=False)
#: A weighting whose stop list bites on a handful of images: words in more than half of
#: them weigh 0.
STOP_HALF = WeightingOptions(tf_power=0.5, stop_fraction=0.5, stop_min_df=0)
#: Settings a test index records: no thumbnails (faster), a plain tf.
SETTINGS = IndexSettings(NO_THUMBS, WeightingOptions(tf_power=1.0))


@pytest.fixture
def index(index_location, small_tree) -> Iterator[VisualIndex]:
    """A new index with the small vocabulary, recording `SETTINGS`, on each backend."""
    with VisualIndex.create(index_location) as visual_index:
        visual_index.set_vocabulary(small_tree, SETTINGS)
        yield visual_index


def _entries(
    index: VisualIndex, pngs: list[bytes], seeds: range | list[int], prefix: str = "img"
) -> list:
    return [index.prepare_entry(f"{prefix}{i}", pngs[i]) for i in seeds]


def _direct_idf(store: IndexStore, num_words: int, weighting: WeightingOptions) -> np.ndarray:
    """The idf of the live images computed from scratch: df by counting their words,
    `ln(N / df)`, 0 for unseen words and for words above the stop limit."""
    words_of = dict(store.iter_image_words())
    df = np.zeros(num_words)
    for words in words_of.values():
        df[np.unique(words)] += 1
    n = len(words_of)
    limit = max(weighting.stop_fraction * n, weighting.stop_min_df)
    with np.errstate(divide="ignore"):
        return np.where((df > 0) & (df <= limit), np.log(n / np.maximum(df, 1)), 0.0)


def _direct_norms(
    words: np.ndarray, word_idf: np.ndarray, weighting: WeightingOptions
) -> tuple[float, float]:
    """L1 and L2 norms of `tf ** tf_power · idf`, from a dense count vector."""
    counts = np.bincount(words, minlength=word_idf.size).astype(float)
    v = counts**weighting.tf_power * np.asarray(word_idf, np.float64)
    return float(np.abs(v).sum()), float(np.sqrt((v * v).sum()))


def _expected_norms(
    store: IndexStore, word_idf: np.ndarray, weighting: WeightingOptions
) -> dict[int, tuple]:
    return {pk: _direct_norms(words, word_idf, weighting) for pk, words in store.iter_image_words()}


def _stored_norms(store: IndexStore) -> dict[int, tuple[float, float]]:
    rows = store.image_rows()
    return {
        int(p): (float(a), float(b))
        for p, a, b, d in zip(rows.pks, rows.norm_l1, rows.norm_l2, rows.deleted, strict=True)
        if not d
    }


def _assert_norms_equal(got: dict, expected: dict, rel: float = 1e-9) -> None:
    assert set(got) == set(expected)
    for pk in expected:
        assert got[pk] == pytest.approx(expected[pk], rel=rel, abs=1e-12), pk


def _rows(store: IndexStore, table) -> int:  # noqa: ANN001 — an SQLAlchemy table
    with store.engine.connect() as conn:
        return int(conn.execute(select(func.count()).select_from(table)).scalar_one())


# -- settings -------------------------------------------------------------------------
def test_index_settings_round_trip_through_meta():
    settings = IndexSettings(
        IndexingOptions(
            features=FeatureOptions(
                max_keypoints=700,
                root_sift=False,
                decode=DecodeOptions(max_side=640, max_pixels=10**6, min_side=8),
            ),
            thumbnails=False,
            thumbnail_side=128,
        ),
        WeightingOptions(tf_power=1.0, stop_fraction=0.1, stop_min_df=3),
    )
    meta = settings.to_meta()
    assert set(meta) == set(IndexSettings.KEYS) and all(isinstance(v, str) for v in meta.values())
    assert IndexSettings.from_meta(meta) == settings


def test_index_settings_from_missing_meta_are_the_defaults():
    assert IndexSettings.from_meta({}) == IndexSettings()
    assert IndexSettings.from_meta({"indexing": None, "weighting": None}) == IndexSettings()
    weighting_only = IndexSettings(weighting=WeightingOptions(tf_power=0.25)).to_meta()
    del weighting_only["indexing"]
    assert IndexSettings.from_meta(weighting_only) == IndexSettings(
        weighting=WeightingOptions(tf_power=0.25)
    )


def test_with_limits_keeps_the_index_max_side_and_takes_the_caller_limits():
    recorded = IndexSettings(
        IndexingOptions(
            features=FeatureOptions(
                max_keypoints=300, decode=DecodeOptions(max_side=500, max_pixels=1000, min_side=100)
            )
        )
    )
    limited = recorded.with_limits(DecodeOptions(max_side=4000, max_pixels=5_000_000, min_side=4))
    decode = limited.indexing.features.decode
    assert (decode.max_side, decode.max_pixels, decode.min_side) == (500, 5_000_000, 4)
    assert (
        limited.indexing.features.max_keypoints == 300 and limited.weighting == recorded.weighting
    )
    assert recorded.indexing.features.decode.max_pixels == 1000  # a copy, the original is untouched


# -- recording a vocabulary -----------------------------------------------------------
def test_vocabulary_and_settings_are_recorded_and_seen_by_another_opening(
    index_location, small_tree
):
    path = index_location
    settings = IndexSettings(
        IndexingOptions(
            features=FeatureOptions(max_keypoints=300, decode=DecodeOptions(max_side=500)),
            thumbnails=False,
        ),
        WeightingOptions(tf_power=1.0),
    )
    with VisualIndex.create(path) as first:
        first.set_vocabulary(small_tree, settings)
        assert first.settings == settings and first.tree is small_tree
        assert (
            IndexSettings.from_meta({key: first.store.get_meta(key) for key in IndexSettings.KEYS})
            == settings
        )
        artifact = first.store.load_vocabulary()
        assert artifact.num_words == small_tree.num_words and artifact.params["branching"] == 4
        limits = DecodeOptions(max_side=2000, max_pixels=1234567, min_side=5)
        with VisualIndex.open(path, limits) as second:
            np.testing.assert_array_equal(second.tree.centers, small_tree.centers)
            assert (
                second.tree.num_words == small_tree.num_words
                and second.tree.options == small_tree.options
            )
            # The index's extraction settings, the opener's input limits.
            assert second.settings == settings.with_limits(limits)
            assert second.feature_options.decode.max_side == 500
            assert second.weighting == WeightingOptions(tf_power=1.0)


def test_settings_cannot_change_once_images_are_indexed(index, scene_pngs, small_tree):
    index.add("one", scene_pngs[0])
    with pytest.raises(IndexStoreError):
        index.set_vocabulary(small_tree, IndexSettings(weighting=WeightingOptions(tf_power=0.25)))
    assert index.settings == SETTINGS
    with VisualIndex.open(index.store.url) as reopened:
        assert reopened.settings == SETTINGS


def test_an_index_without_vocabulary(index_location, scene_pngs):
    path = index_location
    with VisualIndex.create(path) as empty:
        assert empty.tree is None
        with pytest.raises(IndexStoreError):
            empty.require_tree()
        with pytest.raises(IndexStoreError):
            empty.add("one", scene_pngs[0])
    with pytest.raises(IndexStoreError):
        VisualIndex.open(path)
    with VisualIndex.open(path, require_vocabulary=False) as opened:
        assert opened.tree is None and opened.settings == IndexSettings()


def test_opening_a_missing_index_fails_and_creates_nothing(tmp_path):
    with pytest.raises(IndexStoreError):
        VisualIndex.open(tmp_path / "missing.sqlite")
    assert list(tmp_path.iterdir()) == []


def test_opening_writes_nothing(index, scene_pngs):
    index.add("one", scene_pngs[0])
    index.prepare()
    generation = index.store.generation()
    with VisualIndex.open(index.store.url) as reader:
        assert reader.tree is not None and reader.live_image_ids() == {"one"}
    assert index.store.generation() == generation


# -- entries ---------------------------------------------------------------------------
def test_prepare_entry_quantises_the_features(scene_pngs, small_tree):
    entry = prepare_entry(
        "a.png",
        scene_pngs[0],
        small_tree,
        IndexingOptions(),
        source_path="/x/a.png",
        metadata={"k": 1},
    )
    features = extract_features(scene_pngs[0])
    np.testing.assert_array_equal(entry.keypoints, features.keypoints)
    np.testing.assert_array_equal(entry.words, small_tree.quantize(features.descriptors))
    assert (entry.width, entry.height) == (320, 240)
    assert entry.source_path == "/x/a.png" and entry.metadata == {"k": 1}
    assert entry.thumbnail_jpeg[:2] == b"\xff\xd8"
    assert entry.codes is None  # the tree has no descriptor code
    assert prepare_entry("a.png", scene_pngs[0], small_tree, NO_THUMBS).thumbnail_jpeg is None


def test_prepare_entry_follows_the_feature_options(scene_pngs, small_tree):
    capped = prepare_entry(
        "a", scene_pngs[0], small_tree, IndexingOptions(features=FeatureOptions(max_keypoints=40))
    )
    assert len(capped.words) == len(capped.keypoints) == 40


def test_prepare_entry_keeps_a_code_per_feature(scene_pngs, small_tree):
    features = extract_features(scene_pngs[1])
    tree = replace(
        small_tree, code=train_descriptor_code(features.descriptors, DescriptorCodeOptions(dims=16))
    )
    entry = prepare_entry("b", scene_pngs[1], tree, NO_THUMBS)
    assert (
        entry.codes.shape == (features.num_features, tree.code.width)
        and entry.codes.dtype == np.int8
    )
    np.testing.assert_array_equal(entry.codes, tree.code.encode(features.descriptors))


def test_prepare_entry_of_bad_bytes(small_tree):
    with pytest.raises(ImageDecodeError):
        prepare_entry("bad", b"garbage", small_tree)


def test_entry_from_features(scene_pngs, small_tree):
    features = extract_features(scene_pngs[2])
    entry = entry_from_features("x", features, small_tree, thumbnail_jpeg=b"jpg")
    assert entry.words.dtype == np.int32 and len(entry.words) == features.num_features
    assert entry.metadata == {} and entry.thumbnail_jpeg == b"jpg"


def test_the_index_prepares_entries_with_its_recorded_settings(tmp_path, scene_pngs, small_tree):
    settings = IndexSettings(
        IndexingOptions(features=FeatureOptions(max_keypoints=25), thumbnails=False)
    )
    with VisualIndex.create(tmp_path / "index.sqlite") as capped:
        capped.set_vocabulary(small_tree, settings)
        entry = capped.prepare_entry("a", scene_pngs[0])
        assert len(entry.words) == 25 and entry.thumbnail_jpeg is None
        assert capped.extract(scene_pngs[0]).num_features == 25


# -- adding, replacing, deleting --------------------------------------------------------
def test_add_indexes_one_image(index_location, scene_pngs, small_tree):
    with VisualIndex.create(index_location) as index:
        index.set_vocabulary(small_tree, IndexSettings())  # with thumbnails
        outcome = index.add("one", scene_pngs[0], metadata={"title": "t"}, source_path="/p")
        entry = prepare_entry("one", scene_pngs[0], small_tree)
        assert outcome == AddOutcome("one", len(entry.words), replaced=False)
        record = index.get("one")
        assert record.num_features == len(entry.words) > 0 and record.metadata == {"title": "t"}
        assert record.source_path == "/p" and index.thumbnail("one")[:2] == b"\xff\xd8"
        ((geometry, words),) = index.store.keypoints([record.pk]).values()
        np.testing.assert_array_equal(words, entry.words)
        # Stored quantised (`keypoint_store`): positions to 1/65535 of the largest, scale ±2 %,
        # angle ±0.7°.
        np.testing.assert_allclose(
            geometry[:, :2],
            entry.keypoints[:, :2],
            atol=float(entry.keypoints[:, :2].max()) / 65535,
        )
        np.testing.assert_allclose(geometry[:, 2], entry.keypoints[:, 2], rtol=0.02)
        turn = np.abs((geometry[:, 3] - entry.keypoints[:, 3] + 180) % 360 - 180)
        assert turn.max() <= 0.71
        assert index.add("one", scene_pngs[1]).replaced is True


def test_an_image_without_features_is_refused(index):
    flat = encode_png(np.full((240, 320), 128, np.uint8))
    generation = index.store.generation()
    with pytest.raises(NoFeaturesError):
        index.add("flat", flat)
    assert (
        index.store.count_images() == 0 and index.store.generation() == generation
    )  # nothing written


def test_add_replace_delete(index, scene_pngs, small_tree):
    pks = index.add_entries(_entries(index, scene_pngs, range(4)))
    assert len(pks) == len(set(pks)) == 4 and index.store.count_images() == 4
    replaced = index.add("img1", scene_pngs[5])
    assert replaced.replaced and index.store.count_images() == 4
    assert index.get("img1").num_features == replaced.num_features
    assert index.delete("img2") is True and index.delete("img2") is False
    assert index.live_image_ids() == {"img0", "img1", "img3"} and index.get("img2") is None
    # df now counts img0, img3 and the replacement of img1.
    df = index.store.all_document_frequencies(small_tree.num_words)
    expected = np.zeros(small_tree.num_words, np.int64)
    for _, words in index.store.iter_image_words():
        expected[np.unique(words)] += 1
    np.testing.assert_array_equal(df, expected)


# -- weighting -------------------------------------------------------------------------
def test_norms_before_the_first_prepare_use_uniform_idf(index, scene_pngs, small_tree):
    index.add_entries(_entries(index, scene_pngs, range(3)))
    assert index.store.stored_weighting() is None
    ones = np.ones(small_tree.num_words)
    _assert_norms_equal(
        _stored_norms(index.store), _expected_norms(index.store, ones, index.weighting)
    )


def test_entry_norms_use_the_stored_weighting(index, scene_pngs, small_tree):
    batch = _entries(index, scene_pngs, range(2))
    norms = entry_norms(batch, small_tree.num_words, STOP_HALF)
    ones = np.ones(small_tree.num_words)
    np.testing.assert_allclose(
        norms(None), [_direct_norms(e.words, ones, STOP_HALF) for e in batch], rtol=1e-12
    )
    index.add_entries(_entries(index, scene_pngs, range(2, 6)))
    index.prepare()
    stored = index.store.stored_weighting()
    np.testing.assert_allclose(
        norms(stored), [_direct_norms(e.words, stored.idf, STOP_HALF) for e in batch], rtol=1e-12
    )
    assert entry_norms([], small_tree.num_words, STOP_HALF)(stored) == []


@pytest.mark.parametrize("weighting", [WeightingOptions(tf_power=1.0), STOP_HALF])
def test_norms_after_prepare_equal_a_direct_computation(
    tmp_path, scene_pngs, small_tree, weighting
):
    with VisualIndex.create(tmp_path / "index.sqlite") as index:
        index.set_vocabulary(small_tree, IndexSettings(NO_THUMBS, weighting))
        index.add_entries(_entries(index, scene_pngs, range(3)))
        index.add_entries(_entries(index, scene_pngs, range(3, 6)))
        index.add("img0", scene_pngs[7])  # replace
        index.delete("img4")
        expected_idf = _direct_idf(index.store, small_tree.num_words, weighting)
        expected = _expected_norms(index.store, expected_idf, weighting)
        stale = _stored_norms(index.store)
        assert any(
            abs(stale[pk][1] - expected[pk][1]) > 1e-6 for pk in expected
        )  # uniform idf so far …
        summary = index.prepare()
        # … frozen over the 5 live images: idf and norms as computed from scratch.
        stored = index.store.stored_weighting()
        assert stored.idf.dtype == np.float32 and stored.num_images == 5
        np.testing.assert_allclose(stored.idf, expected_idf, rtol=1e-6)
        _assert_norms_equal(_stored_norms(index.store), expected, rel=1e-6)
        assert isinstance(summary, PrepareSummary)
        assert summary.num_images == 5 and summary.num_weighted_words == np.count_nonzero(
            expected_idf
        )
        assert summary.bytes_after > 0 and summary.seconds >= 0
        # Words in fewer than all 5 images weigh ln(5 / df) > 0, unless above the stop limit.
        df = index.store.all_document_frequencies(small_tree.num_words)
        informative = (df > 0) & (df < 5)
        stopped = informative & (df > max(weighting.stop_fraction * 5, weighting.stop_min_df))
        assert np.all(stored.idf[stopped] == 0) and np.all(stored.idf[informative & ~stopped] > 0)
        assert stopped.any() == (
            weighting is STOP_HALF
        )  # the stop list bites on 5 images only there


def test_an_image_added_after_prepare_is_normalised_with_the_frozen_idf(
    index, scene_pngs, small_tree
):
    index.add_entries(_entries(index, scene_pngs, range(4)))
    index.prepare()
    frozen = index.store.stored_weighting()
    before = _stored_norms(index.store)
    index.add("late", scene_pngs[6])
    index.add("img0", scene_pngs[7])  # a replacement too
    # The weighting stays frozen: the new images use it, the others keep their norms.
    after_add = index.store.stored_weighting()
    np.testing.assert_array_equal(after_add.idf, frozen.idf)
    assert (after_add.num_images, after_add.generation) == (frozen.num_images, frozen.generation)
    now = _stored_norms(index.store)
    late, img0 = index.get("late").pk, index.get("img0").pk
    words_of = dict(index.store.iter_image_words())
    for pk in (late, img0):
        assert now[pk] == pytest.approx(
            _direct_norms(words_of[pk], frozen.idf, index.weighting), rel=1e-9
        )
    assert {pk: now[pk] for pk in before if pk in now} == {
        pk: before[pk] for pk in before if pk in now
    }
    assert index.needs_prepare()
    # The next prepare freezes a new weighting over the 5 live images.
    index.prepare()
    refrozen = index.store.stored_weighting()
    assert refrozen.num_images == 5 and refrozen.generation > frozen.generation
    expected_idf = _direct_idf(index.store, small_tree.num_words, index.weighting)
    _assert_norms_equal(
        _stored_norms(index.store),
        _expected_norms(index.store, expected_idf, index.weighting),
        rel=1e-6,
    )


def test_needs_prepare(index, scene_pngs):
    assert index.needs_prepare()  # never prepared
    index.prepare()
    assert not index.needs_prepare()
    index.add("one", scene_pngs[0])
    assert index.needs_prepare()
    index.prepare()
    assert not index.needs_prepare()
    assert index.delete("missing") is False
    assert not index.needs_prepare()  # nothing was deleted
    assert index.delete("one")
    assert index.needs_prepare()
    index.prepare()
    assert not index.needs_prepare()


def test_prepare_of_an_empty_index(index, small_tree):
    summary = index.prepare()
    assert (summary.num_images, summary.num_weighted_words) == (0, 0)
    stored = index.store.stored_weighting()
    assert stored.num_images == 0
    np.testing.assert_array_equal(stored.idf, np.zeros(small_tree.num_words, np.float32))
    assert index.store.image_rows().pks.size == 0


def test_prepare_merges_segments_and_purges_deleted_images(tmp_path, scene_pngs, small_tree):
    with VisualIndex.create(tmp_path / "index.sqlite") as index:
        index.set_vocabulary(small_tree, IndexSettings())  # with thumbnails
        for i in range(4):
            index.add_entries(_entries(index, scene_pngs, [i]))
        assert index.delete("img1")
        assert index.store.num_segments() == 4 and _rows(index.store, images) == 4
        index.prepare()
        assert index.store.num_segments() == 1 and not index.needs_prepare()
        live = {index.get(f"img{i}").pk for i in (0, 2, 3)}
        # Deleted images' postings, keypoints, thumbnails and records are gone.
        pks = index.store.read_postings(np.arange(small_tree.num_words)).image_pks
        assert set(pks.tolist()) == live
        assert (
            _rows(index.store, images)
            == _rows(index.store, keypoints)
            == _rows(index.store, thumbnails)
            == 3
        )
        assert set(index.store.image_rows().pks.tolist()) == live
        expected_idf = _direct_idf(index.store, small_tree.num_words, index.weighting)
        _assert_norms_equal(
            _stored_norms(index.store),
            _expected_norms(index.store, expected_idf, index.weighting),
            rel=1e-6,
        )


def test_stored_norms_match_image_norms(index, scene_pngs):
    """`image_norms` (what the index uses) agrees with the dense computation of these tests."""
    index.add_entries(_entries(index, scene_pngs, range(3)))
    index.prepare()
    stored = index.store.stored_weighting()
    for _, words in index.store.iter_image_words():
        assert image_norms(words, stored.idf, index.weighting) == pytest.approx(
            _direct_norms(words, stored.idf, index.weighting), rel=1e-12
        )
