"""`IndexStore`: catalogue, document frequencies, postings, compaction, generations,
keypoints, vocabulary, schema version and transaction atomicity."""

from __future__ import annotations

import sqlite3
from dataclasses import replace
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest
from sqlalchemy import create_engine, func, inspect, make_url, select
from synthetic_entries import make_entry, naive_df, naive_postings, random_entries, read_back

from viewfinder.storage import inverted_file
from viewfinder.storage.database import database_url
from viewfinder.storage.index_store import SCHEMA_VERSION, IndexStore, IndexStoreError
from viewfinder.storage.keypoint_store import KEYPOINT_DTYPE
from viewfinder.storage.schema import descriptor_codes, images, keypoints, postings, thumbnails
from viewfinder.storage.vocabulary_store import VocabularyArtifact

NUM_WORDS = 80


def _norms(entries) -> list[tuple[float, float]]:
    return [(float(i + 1), float(i + 2)) for i in range(len(entries))]


def _add(store: IndexStore, entries) -> list[int]:
    return store.add_images(entries, _norms(entries))


def _live_rows(store: IndexStore) -> list[tuple[int, str]]:
    with store.engine.connect() as conn:
        return [
            tuple(r)
            for r in conn.execute(
                select(images.c.pk, images.c.image_id).where(images.c.deleted.is_(False))
            )
        ]


def _all_df(store: IndexStore) -> np.ndarray:
    return store.all_document_frequencies(NUM_WORDS)


def _postings_rows(store: IndexStore) -> list[tuple]:
    with store.engine.connect() as conn:
        return sorted(tuple(r) for r in conn.execute(select(postings)))


# -- catalogue -------------------------------------------------------------------------
def test_add_images_records_the_catalogue(store):
    entry = make_entry(
        "a/b.jpg",
        [1, 2, 2, 5],
        width=640,
        height=480,
        source_path="/data/a/b.jpg",
        metadata={"title": "Bridge", "n": 3},
        thumbnail_jpeg=b"\xff\xd8thumb",
    )
    (pk,) = store.add_images([entry], [(1.5, 2.5)])
    record = store.get_image("a/b.jpg")
    assert record.pk == pk and record.image_id == "a/b.jpg"
    assert (record.width, record.height, record.num_features) == (640, 480, 4)
    assert record.source_path == "/data/a/b.jpg" and record.metadata == {"title": "Bridge", "n": 3}
    assert isinstance(record.added_at, datetime)
    assert store.thumbnail("a/b.jpg") == b"\xff\xd8thumb"
    assert store.count_images() == 1 and store.count_features() == 4
    assert store.live_image_ids() == {"a/b.jpg"}
    assert store.images_by_pk([pk])[pk].image_id == "a/b.jpg"
    rows = store.image_rows()
    pks, l1, l2, deleted = rows.pks, rows.norm_l1, rows.norm_l2, rows.deleted
    assert (
        pks.tolist() == [pk] and l1.tolist() == [1.5] and l2.tolist() == [2.5] and not deleted.any()
    )


def test_image_sizes_are_those_of_the_live_records(store):
    entries = [make_entry(f"s{i}", [i + 1], width=100 + i, height=50 + i) for i in range(3)]
    pks = _add(store, entries)
    assert store.delete_image("s1")
    assert store.image_sizes([*pks, 10_000]) == {pks[0]: (100, 50), pks[2]: (102, 52)}
    assert store.image_sizes([]) == {}


def test_thumbnails_are_read_by_pk_in_one_call(store):
    entries = [
        make_entry("with", [1], thumbnail_jpeg=b"\xff\xd8one"),
        make_entry("without", [2]),
        make_entry("other", [3], thumbnail_jpeg=b"\xff\xd8two"),
    ]
    pks = _add(store, entries)
    found = store.thumbnails([*pks, 10_000])
    assert found == {pks[0]: b"\xff\xd8one", pks[2]: b"\xff\xd8two"}
    assert all(isinstance(jpeg, bytes) for jpeg in found.values())
    assert store.thumbnails([]) == {}


def test_empty_batch_writes_nothing(store):
    generation = store.generation()
    assert store.add_images([], []) == []
    assert store.generation() == generation and store.count_images() == 0


def test_pks_ascend_and_list_images_pages(store):
    entries = random_entries(7, NUM_WORDS, seed=1)
    pks = _add(store, entries[:3]) + _add(store, entries[3:])
    assert pks == sorted(pks) and len(set(pks)) == 7
    assert [r.image_id for r in store.list_images(offset=2, limit=3)] == ["img2", "img3", "img4"]
    assert [r.pk for r in store.list_images()] == pks
    assert store.get_image("nope") is None and store.thumbnail("img0") is None


def test_replace_by_image_id(store):
    old = make_entry("x", [1, 2, 3], width=100, height=50)
    new = make_entry("x", [3, 4], width=200, height=80)
    (old_pk,) = _add(store, [old])
    (new_pk,) = _add(store, [new])
    assert new_pk != old_pk
    assert store.count_images() == 1 and store.count_features() == 2
    record = store.get_image("x")
    assert record.pk == new_pk and (record.width, record.height) == (200, 80)
    assert store.deleted_since(0).tolist() == [old_pk]
    assert _live_rows(store) == [(new_pk, "x")]


def test_delete_image(store):
    entries = random_entries(3, NUM_WORDS, seed=2)
    pks = _add(store, entries)
    assert store.delete_image("img1") is True
    assert store.delete_image("img1") is False
    assert store.delete_image("never-added") is False
    assert store.count_images() == 2 and store.live_image_ids() == {"img0", "img2"}
    assert store.get_image("img1") is None
    assert store.count_features() == len(entries[0].words) + len(entries[2].words)
    assert store.deleted_since(0).tolist() == [pks[1]]
    assert store.image_rows().deleted.tolist() == [False, True, False]
    assert [pk for pk, _ in store.iter_image_words()] == [pks[0], pks[2]]


def test_a_deleted_image_can_be_added_again(store):
    _add(store, [make_entry("x", [1, 2])])
    store.delete_image("x")
    (pk,) = _add(store, [make_entry("x", [2, 3])])
    assert store.get_image("x").pk == pk and store.count_images() == 1
    np.testing.assert_array_equal(store.document_frequencies(np.array([1, 2, 3])), [0, 1, 1])


def test_a_batch_naming_one_image_twice_keeps_one_live_row(store):
    """Add-or-replace by id within one batch: the last entry of an id should win."""
    _add(store, [make_entry("x", [1]), make_entry("x", [2])])
    assert len(_live_rows(store)) == 1, "two live rows share image_id 'x'"
    np.testing.assert_array_equal(store.document_frequencies(np.array([1, 2])), [0, 1])


@pytest.mark.parametrize("as_function", [False, True])
def test_a_repeated_id_keeps_the_norms_of_its_last_entry(store, as_function):
    """Norms given for the batch as passed (a list, or a function of the stored weighting)
    stay with their own images when a repeated id is dropped."""
    batch = [make_entry("x", [1]), make_entry("y", [2]), make_entry("x", [3])]
    norms = [(1.0, 10.0), (2.0, 20.0), (3.0, 30.0)]
    store.add_images(batch, (lambda _weighting: norms) if as_function else norms)
    with store.engine.connect() as conn:
        stored = dict(
            conn.execute(
                select(images.c.image_id, images.c.norm_l2).where(images.c.deleted.is_(False))
            ).all()
        )
    assert stored == {"x": 30.0, "y": 20.0}


# -- document frequencies -----------------------------------------------------------------
def test_df_counts_follow_add_replace_and_delete(store):
    entries = random_entries(10, NUM_WORDS, seed=3)
    _add(store, entries[:6])
    _add(store, entries[6:])
    np.testing.assert_array_equal(_all_df(store), naive_df(entries, NUM_WORDS))

    replacement = make_entry("img4", [0, 0, 1, 79])
    _add(store, [replacement])
    live = {e.image_id: e for e in entries}
    live["img4"] = replacement
    np.testing.assert_array_equal(_all_df(store), naive_df(list(live.values()), NUM_WORDS))

    for image_id in ("img0", "img7"):
        store.delete_image(image_id)
        del live[image_id]
    np.testing.assert_array_equal(_all_df(store), naive_df(list(live.values()), NUM_WORDS))
    words = np.array([79, 0, 13, 500])
    np.testing.assert_array_equal(
        store.document_frequencies(words),
        np.append(naive_df(list(live.values()), NUM_WORDS)[words[:3]], 0),
    )


def test_df_counts_an_image_once_per_word(store):
    _add(store, [make_entry("a", [7, 7, 7, 8]), make_entry("b", [7])])
    np.testing.assert_array_equal(store.document_frequencies(np.array([7, 8])), [2, 1])


def test_df_counts_survive_compaction(store):
    entries = random_entries(8, NUM_WORDS, seed=4)
    _add(store, entries[:4])
    _add(store, entries[4:])
    store.delete_image("img2")
    before = _all_df(store)
    store.compact()
    np.testing.assert_array_equal(_all_df(store), before)


# -- postings --------------------------------------------------------------------------
def test_postings_read_back_as_arrays_per_word(store):
    entries = random_entries(9, NUM_WORDS, seed=5)
    pks = _add(store, entries[:5]) + _add(store, entries[5:])
    expected = naive_postings(entries, pks)
    assert read_back(store, range(NUM_WORDS)) == expected
    # One row per (word, segment): two batches, so each word has at most two rows.
    rows = _postings_rows(store)
    per_batch = [{int(w) for e in part for w in e.words} for part in (entries[:5], entries[5:])]
    assert len(rows) == sum(len(words) for words in per_batch)
    assert store.num_segments() == 2
    for _word_id, _, pk_blob, tf_blob, *_ in rows:
        assert len(pk_blob) == 4 * len(tf_blob)  # no count past 255 here: one byte each
        assert np.all(np.diff(np.frombuffer(pk_blob, np.int32)) > 0)


def test_compaction_merges_segments_and_drops_deleted_images(store):
    entries = random_entries(12, NUM_WORDS, seed=6)
    pks = []
    for start in range(0, 12, 3):
        pks += _add(store, entries[start : start + 3])
    replacement = make_entry("img5", [1, 2, 3, 3])
    (new_pk,) = _add(store, [replacement])
    store.delete_image("img9")
    assert store.num_segments() == 5

    store.compact()
    assert store.num_segments() == 1
    live_entries = [e for e in entries if e.image_id not in ("img5", "img9")] + [replacement]
    live_pks = [
        pk for pk, e in zip(pks, entries, strict=True) if e.image_id not in ("img5", "img9")
    ] + [new_pk]
    assert read_back(store, range(NUM_WORDS)) == naive_postings(live_entries, live_pks)
    rows = _postings_rows(store)
    assert len(rows) == len({int(w) for e in live_entries for w in e.words})  # one row per word

    # Adding after compaction opens a new segment; compaction merges it again.
    extra = make_entry("extra", [1, 79])
    (extra_pk,) = _add(store, [extra])
    assert store.num_segments() == 2
    store.compact()
    assert store.num_segments() == 1
    assert read_back(store, range(NUM_WORDS)) == naive_postings(
        live_entries + [extra], live_pks + [extra_pk]
    )


def test_compaction_of_an_index_whose_images_are_all_deleted(store):
    _add(store, random_entries(3, NUM_WORDS, seed=7))
    for i in range(3):
        store.delete_image(f"img{i}")
    store.compact()
    assert store.num_segments() == 0 and _postings_rows(store) == []


def test_compaction_of_an_empty_index(store):
    store.compact()
    assert store.num_segments() == 0


def test_images_without_features(store):
    empty = make_entry("blank", [])
    (pk,) = _add(store, [empty, make_entry("one", [4])])[:1]
    assert store.get_image("blank").num_features == 0
    geometry, words = store.keypoints([pk])[pk]
    assert geometry.shape == (0, 4) and words.shape == (0,)
    assert store.document_frequencies(np.array([4])).tolist() == [1]


# -- generation --------------------------------------------------------------------------
def test_generation_changes_on_every_write(store):
    seen = [store.generation()]

    def wrote():
        seen.append(store.generation())
        assert seen[-1] != seen[-2], "a write left the generation unchanged"

    store.save_vocabulary(VocabularyArtifact(b"tree", 1, 10, {}))
    wrote()
    _add(store, [make_entry("a", [1, 2])])
    wrote()
    _add(store, [make_entry("a", [2, 3])])  # replace
    wrote()
    _add(store, [make_entry("b", [3])])
    wrote()
    store.delete_image("b")
    wrote()
    store.freeze_weighting(
        NUM_WORDS, lambda df, n: np.ones(NUM_WORDS), lambda words, idf: (1.0, 1.0)
    )
    wrote()
    store.compact()
    wrote()
    assert seen == sorted(seen)


def test_generation_persists_across_reopening(index_location):
    store = IndexStore(index_location)
    _add(store, [make_entry("a", [1])])
    generation = store.generation()
    store.close()
    again = IndexStore(index_location, create=False)
    assert again.generation() == generation and again.count_images() == 1
    again.close()


def test_freeze_weighting_stores_the_idf_and_every_live_norm_in_one_write(store):
    pks = _add(store, random_entries(3, NUM_WORDS, seed=8))
    store.delete_image("img1")
    assert store.stored_weighting() is None and store.epoch() == 0
    seen = {}

    def make_idf(df, num_images):
        seen["df"], seen["n"] = df.copy(), num_images
        return np.arange(NUM_WORDS, dtype=np.float64)

    def norms(words, word_idf):
        np.testing.assert_array_equal(word_idf, np.arange(NUM_WORDS, dtype=np.float32))
        return float(len(words)), float(words.sum())

    stored = store.freeze_weighting(NUM_WORDS, make_idf, norms)
    np.testing.assert_array_equal(seen["df"], _all_df(store))
    assert seen["n"] == 2 and stored.num_images == 2 and stored.generation == store.generation()
    again = store.stored_weighting()
    np.testing.assert_array_equal(again.idf, np.arange(NUM_WORDS, dtype=np.float32))
    assert again.generation == stored.generation and store.epoch() == stored.generation
    rows = store.image_rows()
    live = {pk: words for pk, words in store.iter_image_words()}
    for pk, l1, l2, deleted in zip(rows.pks, rows.norm_l1, rows.norm_l2, rows.deleted, strict=True):
        if not deleted:
            assert (l1, l2) == (len(live[pk]), live[pk].sum())
    assert store.image_rows(after_pk=pks[1]).pks.tolist() == [pks[2]]


def test_a_norms_function_is_called_with_the_stored_weighting(store):
    seen = []
    _add(store, random_entries(2, NUM_WORDS, seed=3))
    store.add_images([make_entry("x", [1, 2])], lambda stored: seen.append(stored) or [(1.0, 2.0)])
    stored = store.freeze_weighting(
        NUM_WORDS, lambda df, n: np.ones(NUM_WORDS), lambda w, i: (1.0, 1.0)
    )
    store.add_images([make_entry("y", [1, 2])], lambda s: seen.append(s) or [(1.0, 2.0)])
    assert seen[0] is None and seen[1].generation == stored.generation


def test_meta_values(store):
    assert store.get_meta("weighting") is None
    store.set_meta("weighting", '{"tf_power": 1.0}')
    store.set_meta("weighting", '{"tf_power": 0.5}')
    assert store.get_meta("weighting") == '{"tf_power": 0.5}'


# -- keypoints ----------------------------------------------------------------------------
def test_keypoints_round_trip(store):
    entries = random_entries(4, NUM_WORDS, seed=9)
    pks = _add(store, entries)
    got = store.keypoints(pks[1:3] + [9999])
    assert set(got) == set(pks[1:3])
    for pk, entry in zip(pks[1:3], entries[1:3], strict=True):
        geometry, words = got[pk]
        np.testing.assert_array_equal(words, entry.words)
        # Quantised as `keypoint_store` documents (its tests bound each field).
        np.testing.assert_allclose(
            geometry[:, :2],
            entry.keypoints[:, :2],
            atol=float(entry.keypoints[:, :2].max()) / 65535,
        )
        np.testing.assert_allclose(geometry[:, 2], entry.keypoints[:, 2], rtol=0.02)


def test_iter_image_words_pages_over_live_images(store):
    entries = random_entries(7, NUM_WORDS, seed=10)
    pks = _add(store, entries)
    store.delete_image("img3")
    got = list(store.iter_image_words(batch_size=2))
    assert [pk for pk, _ in got] == [
        pk for pk, e in zip(pks, entries, strict=True) if e.image_id != "img3"
    ]
    for (_, words), entry in zip(got, [e for e in entries if e.image_id != "img3"], strict=True):
        np.testing.assert_array_equal(words, entry.words)


# -- vocabulary -----------------------------------------------------------------------------
def test_vocabulary_save_and_load(store):
    assert store.load_vocabulary() is None
    store.save_vocabulary(VocabularyArtifact(b"\x00first", 1, 64, {"branching": 4}))
    store.save_vocabulary(
        VocabularyArtifact(b"\x00second\xff", 2, 100, {"branching": 10, "depth": 2})
    )
    artifact = store.load_vocabulary()
    assert artifact.data == b"\x00second\xff" and artifact.format_version == 2
    assert artifact.num_words == 100 and artifact.params == {"branching": 10, "depth": 2}
    assert isinstance(artifact.created_at, datetime)


def test_a_vocabulary_past_the_keypoint_word_range_is_refused(store):
    with pytest.raises(IndexStoreError, match="smaller tree"):
        store.save_vocabulary(VocabularyArtifact(b"huge", 1, 17**6, {"branching": 17, "depth": 6}))
    assert store.load_vocabulary() is None


def test_vocabulary_cannot_change_once_images_are_indexed(store):
    store.save_vocabulary(VocabularyArtifact(b"tree", 1, 10, {}))
    _add(store, [make_entry("a", [1])])
    with pytest.raises(IndexStoreError):
        store.save_vocabulary(VocabularyArtifact(b"other", 1, 10, {}))
    assert store.load_vocabulary().data == b"tree"


# -- opening --------------------------------------------------------------------------------
def test_schema_version_is_written_and_checked(index_location):
    path = index_location
    store = IndexStore(path)
    assert store.get_meta("schema_version") == str(SCHEMA_VERSION)
    store.set_meta("schema_version", str(SCHEMA_VERSION + 1))
    store.close()
    with pytest.raises(IndexStoreError, match="schema version"):
        IndexStore(path)
    with pytest.raises(IndexStoreError):
        IndexStore(path, create=False)


def _two_byte_tfs(conn: sqlite3.Connection) -> None:
    """Posting term counts as schemas 2–4 wrote them: `uint16`."""
    for word, segment, pks, tfs in conn.execute(
        "SELECT word_id, segment_id, image_pks, tfs FROM postings"
    ).fetchall():
        old = inverted_file.decode_tfs([tfs], [len(pks) // 4]).astype("<u2").tobytes()
        conn.execute(
            "UPDATE postings SET tfs = ? WHERE word_id = ? AND segment_id = ?", (old, word, segment)
        )


def _downgrade_to_version_4(path) -> None:
    """Rewrite an index as schema version 4 wrote it: `uint16` term counts, 10-byte
    keypoint records (word as `int32`)."""
    old = np.dtype([("x", "<u2"), ("y", "<u2"), ("scale", "u1"), ("angle", "u1"), ("word", "<i4")])
    with sqlite3.connect(path) as conn:
        for pk, data in conn.execute("SELECT image_pk, data FROM keypoints").fetchall():
            current = np.frombuffer(data, KEYPOINT_DTYPE, offset=4)
            records = np.empty(current.size, old)
            for name in ("x", "y", "scale", "angle"):
                records[name] = current[name]
            records["word"] = (
                current["word_low"].astype(np.int32) | current["word_high"].astype(np.int32) << 16
            )
            conn.execute(
                "UPDATE keypoints SET data = ? WHERE image_pk = ?",
                (data[:4] + records.tobytes(), pk),
            )
        _two_byte_tfs(conn)
        conn.execute("ALTER TABLE postings DROP COLUMN geometry")
        conn.execute("ALTER TABLE weighting DROP COLUMN hub_factors")
        conn.execute("UPDATE meta SET value = '4' WHERE key = 'schema_version'")


def _downgrade_to_version_2(path) -> None:
    """Rewrite an index as schema version 2 wrote it: no `postings.signatures`, keypoints
    as float32 positions and float16 scale and angle, `uint16` term counts."""
    from viewfinder.storage.keypoint_store import unpack_keypoints

    conn = sqlite3.connect(path)
    _two_byte_tfs(conn)
    old = np.dtype(
        [("x", "<f4"), ("y", "<f4"), ("scale", "<f2"), ("angle", "<f2"), ("word", "<i4")]
    )
    for pk, data in conn.execute("SELECT image_pk, data FROM keypoints").fetchall():
        geometry, words = unpack_keypoints(data)
        records = np.empty(len(words), old)
        records["x"], records["y"], records["scale"], records["angle"] = geometry.T
        records["word"] = words
        conn.execute("UPDATE keypoints SET data = ? WHERE image_pk = ?", (records.tobytes(), pk))
    conn.execute("ALTER TABLE postings DROP COLUMN signatures")
    conn.execute("ALTER TABLE postings DROP COLUMN geometry")
    conn.execute("ALTER TABLE weighting DROP COLUMN hub_factors")
    conn.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()


def test_a_version_2_index_is_upgraded_when_opened_for_writing(tmp_path):
    path = tmp_path / "index.sqlite"
    store = IndexStore(path)
    entries = random_entries(6, NUM_WORDS, seed=8)
    pks = _add(store, entries)
    before_geometry = store.keypoints(pks)
    before_postings = read_back(store, range(NUM_WORDS))
    store.close()
    _downgrade_to_version_2(path)
    with pytest.raises(IndexStoreError, match="prepare"):  # a reader does not write
        IndexStore(path, create=False)
    store = IndexStore(path)
    assert store.get_meta("schema_version") == str(SCHEMA_VERSION)
    after_geometry = store.keypoints(pks)
    for pk in pks:
        np.testing.assert_allclose(
            after_geometry[pk][0], before_geometry[pk][0], rtol=0.02, atol=0.05
        )
        np.testing.assert_array_equal(after_geometry[pk][1], before_geometry[pk][1])
    assert read_back(store, range(NUM_WORDS)) == before_postings
    assert store.read_postings(np.arange(NUM_WORDS)).signatures is None  # old rows have none
    store.close()
    IndexStore(path, create=False).close()


def test_a_version_4_index_is_repacked_when_prepared(tmp_path):
    path = tmp_path / "index.sqlite"
    store = IndexStore(path)
    rng = np.random.default_rng(12)
    entries = [
        replace(e, signatures=rng.integers(0, 2**63, e.words.size, dtype=np.uint64))
        for e in random_entries(8, NUM_WORDS, seed=12)
    ]
    pks = _add(store, entries[:4]) + _add(store, entries[4:])
    before_geometry = store.keypoints(pks)
    before_postings = read_back(store, range(NUM_WORDS))
    before_signatures = store.read_postings(np.arange(NUM_WORDS)).signatures
    store.close()

    def sizes() -> tuple[int, int]:
        with sqlite3.connect(path) as conn:
            return conn.execute(
                "SELECT (SELECT SUM(LENGTH(data)) FROM keypoints), "
                "(SELECT SUM(LENGTH(tfs)) FROM postings)"
            ).fetchone()

    current_sizes = sizes()
    _downgrade_to_version_4(path)
    old_sizes = sizes()
    assert old_sizes[0] > current_sizes[0] and old_sizes[1] > current_sizes[1]
    with pytest.raises(IndexStoreError, match="prepare"):
        IndexStore(path, create=False)
    store = IndexStore(path, create=False, upgrade=True)
    assert store.get_meta("schema_version") == str(SCHEMA_VERSION)
    assert sizes() == current_sizes
    after_geometry = store.keypoints(pks)
    for pk in pks:
        np.testing.assert_array_equal(after_geometry[pk][0], before_geometry[pk][0])
        np.testing.assert_array_equal(after_geometry[pk][1], before_geometry[pk][1])
    assert read_back(store, range(NUM_WORDS)) == before_postings
    assert before_signatures is not None
    np.testing.assert_array_equal(
        store.read_postings(np.arange(NUM_WORDS)).signatures, before_signatures
    )
    store.close()


def test_a_version_3_index_loses_its_document_frequency_table(tmp_path):
    path = tmp_path / "index.sqlite"
    store = IndexStore(path)
    entries = random_entries(5, NUM_WORDS, seed=3)
    _add(store, entries)
    store.close()
    _downgrade_to_version_4(path)
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE word_stats (word_id INTEGER PRIMARY KEY, df INTEGER NOT NULL)")
        conn.execute("INSERT INTO word_stats VALUES (1, 99)")
        conn.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")
    with pytest.raises(IndexStoreError, match="prepare"):
        IndexStore(path, create=False)
    store = IndexStore(path, create=False, upgrade=True)
    assert store.get_meta("schema_version") == str(SCHEMA_VERSION)
    np.testing.assert_array_equal(
        store.all_document_frequencies(NUM_WORDS), naive_df(entries, NUM_WORDS)
    )
    store.close()
    with sqlite3.connect(path) as conn:
        assert (
            conn.execute("SELECT name FROM sqlite_master WHERE name = 'word_stats'").fetchall()
            == []
        )


def test_opening_a_missing_index_without_create_fails(tmp_path):
    with pytest.raises(IndexStoreError):
        IndexStore(tmp_path / "missing.sqlite", create=False)
    assert not (tmp_path / "missing.sqlite").exists()


def test_an_empty_database_is_not_an_index_and_is_left_empty(postgres_url):
    with pytest.raises(IndexStoreError, match="not a Viewfinder index") as caught:
        IndexStore(postgres_url, create=False)
    assert make_url(postgres_url).password not in str(caught.value)
    engine = create_engine(postgres_url)
    try:
        assert inspect(engine).get_table_names() == []
    finally:
        engine.dispose()


def test_describe(store, backend):
    _add(store, [make_entry("a", [1, 2, 3])])
    info = store.describe()
    assert info["images"] == 1 and info["features"] == 3 and info["segments"] == 1
    assert info["bytes"] > 0
    if backend == "sqlite":
        assert info["url"].startswith("sqlite:///")
    else:  # a server's URL, its password masked
        assert info["url"].startswith("postgresql+psycopg://viewfinder:***@")
        assert make_url(store.url).password not in str(info)


def test_an_in_memory_index_has_no_size():
    store = IndexStore("sqlite://")
    _add(store, [make_entry("a", [1])])
    assert store.count_images() == 1 and store.size_bytes() is None
    store.close()


# -- atomicity ------------------------------------------------------------------------------
def _snapshot(store: IndexStore) -> dict:
    with store.engine.connect() as conn:
        counts = {
            t.name: conn.execute(select(func.count()).select_from(t)).scalar_one()
            for t in (images, keypoints, postings)
        }
    return {
        "generation": store.generation(),
        "live": store.live_image_ids(),
        "counts": counts,
        "df": _all_df(store).tolist(),
        "postings": _postings_rows(store),
        "deleted": store.deleted_since(0).tolist(),
    }


def test_a_batch_that_fails_midway_leaves_nothing_behind(store):
    _add(store, random_entries(3, NUM_WORDS, seed=11))
    before = _snapshot(store)
    good = make_entry("new-good", [1, 2, 3])
    replacing = make_entry("img1", [4, 5])  # would replace (delete) img1
    bad = make_entry("new-bad", [6, 7, 8, 9])
    bad = type(bad)(**{**bad.__dict__, "words": bad.words[:3]})  # 4 keypoints, 3 words
    with pytest.raises(ValueError):
        store.add_images([good, replacing, bad], _norms([good, replacing, bad]))
    assert _snapshot(store) == before
    assert store.get_image("new-good") is None and store.get_image("img1") is not None
    # The store is still usable afterwards.
    _add(store, [good])
    assert store.count_images() == 4


def test_a_failed_batch_leaves_no_trace_for_another_connection(index_location):
    store = IndexStore(index_location)
    _add(store, [make_entry("a", [1])])
    bad = make_entry("b", [1, 2])
    bad = type(bad)(**{**bad.__dict__, "keypoints": bad.keypoints[:1]})
    with pytest.raises(ValueError):
        store.add_images([make_entry("c", [3]), bad], [(1, 1), (1, 1)])
    store.close()
    other = create_engine(database_url(index_location))  # another engine: its own connections
    try:
        with other.connect() as conn:
            assert conn.execute(select(images.c.image_id)).all() == [("a",)]
            assert conn.execute(select(func.count()).select_from(keypoints)).scalar_one() == 1
            (pk,) = conn.execute(select(images.c.pk)).scalars()
            assert [
                tuple(r) for r in conn.execute(select(postings.c.word_id, postings.c.image_pks))
            ] == [(1, np.array([pk], "<i4").tobytes())]
    finally:
        other.dispose()


# -- concurrent writers -------------------------------------------------------------------------
def test_two_writers_racing_get_distinct_generations(index_location):
    """Writer A reads the generation, then writer B commits a whole batch, then A goes on.
    Each committed write must still change the generation (readers poll it) and A's
    segment must not collide with B's."""
    import threading

    store_a, store_b = IndexStore(index_location), IndexStore(index_location)
    start = store_a.generation()
    a_has_read, b_done = threading.Event(), threading.Event()
    original = IndexStore._get_meta

    def paused_get_meta(conn, key):
        value = original(conn, key)
        if key == "generation" and not a_has_read.is_set():
            a_has_read.set()
            b_done.wait(timeout=1.0)  # a correct store holds the write lock here: B waits for A
        return value

    store_a._get_meta = paused_get_meta  # only A's instance pauses
    errors: list[BaseException] = []

    def write_b():
        a_has_read.wait(timeout=5.0)
        try:
            _add(store_b, [make_entry("b", [1, 2, 3])])
        except BaseException as exc:  # noqa: BLE001 — reported below
            errors.append(exc)
        finally:
            b_done.set()

    thread = threading.Thread(target=write_b)
    thread.start()
    try:
        _add(
            store_a, [make_entry("a", [1, 2, 3])]
        )  # same words: same (word, segment) keys if ids collide
    except BaseException as exc:  # noqa: BLE001
        errors.append(exc)
    thread.join(timeout=40.0)
    assert not errors, errors
    assert store_a.live_image_ids() == {"a", "b"}
    assert store_a.generation() == start + 2, "one of the two commits did not change the generation"
    assert store_a.num_segments() == 2
    store_a.close()
    store_b.close()


# -- descriptor codes --------------------------------------------------------------------
def test_descriptor_codes_are_stored_per_image(store):
    rng = np.random.default_rng(7)
    coded = make_entry(
        "coded",
        rng.integers(0, NUM_WORDS, 30),
        rng,
        codes=rng.integers(-127, 128, (30, 16)).astype(np.int8),
    )
    plain = make_entry("plain", rng.integers(0, NUM_WORDS, 10), rng)
    pk_coded, pk_plain = _add(store, [coded, plain])
    got = store.descriptor_codes([pk_coded, pk_plain])
    assert set(got) == {pk_coded}
    np.testing.assert_array_equal(got[pk_coded], coded.codes)
    assert got[pk_coded].dtype == np.int8


def test_codes_that_do_not_match_the_keypoints_are_refused_and_nothing_is_written(store):
    rng = np.random.default_rng(8)
    bad = make_entry("bad", rng.integers(0, NUM_WORDS, 30), rng, codes=np.zeros((29, 16), np.int8))
    with pytest.raises(ValueError, match="codes"):
        _add(store, [bad])
    assert store.count_images() == 0


# -- purging deleted images ----------------------------------------------------------------
def _row_counts(store: IndexStore) -> dict[str, int]:
    with store.engine.connect() as conn:
        return {
            t.name: conn.execute(select(func.count()).select_from(t)).scalar_one()
            for t in (images, keypoints, descriptor_codes, thumbnails)
        }


def test_compaction_purges_deleted_images_and_gives_the_space_back(index_location, backend):
    """Half the images deleted, then compacted: their rows are gone and (SQLite) the file
    shrinks."""
    rng = np.random.default_rng(5)
    store = IndexStore(index_location)
    entries = []
    for i in range(60):
        words = rng.integers(0, NUM_WORDS, 800).astype(np.int32)
        entry = make_entry(f"img{i:02d}", words, rng, thumbnail_jpeg=rng.bytes(12_000))
        entries.append(
            replace(entry, codes=rng.integers(-127, 128, (words.size, 32), dtype=np.int8))
        )
    for start in range(0, 60, 10):
        _add(store, entries[start : start + 10])
    store.compact()
    full = store.size_bytes()
    for i in range(0, 60, 2):
        assert store.delete_image(f"img{i:02d}")
    assert _row_counts(store)["images"] == 60  # deletion only flags …
    store.compact()
    assert _row_counts(store) == {
        "images": 30,
        "keypoints": 30,
        "descriptor_codes": 30,
        "thumbnails": 30,
    }
    assert store.deleted_since(0).size == 0 and store.count_images() == 30
    after = store.size_bytes()
    if backend == "sqlite":  # (PostgreSQL's autovacuum reclaims dead rows later)
        assert after < 0.6 * full, (
            full,
            after,
        )  # … the purge gives the pages back to the file system
    assert store.live_image_ids() == {f"img{i:02d}" for i in range(1, 60, 2)}
    store.close()


@pytest.mark.parametrize("content", [b"", b"this is not a database" * 100])
def test_a_file_that_is_not_an_index_is_refused_clearly(tmp_path, content):
    path = tmp_path / "other.sqlite"
    path.write_bytes(content)
    with pytest.raises(IndexStoreError, match="not a Viewfinder index"):
        IndexStore(path, create=False)
    assert path.read_bytes() == content


def test_another_sqlite_database_is_refused_and_left_as_it_was(tmp_path):
    path = tmp_path / "other.sqlite"
    with sqlite3.connect(path) as raw:
        raw.execute("CREATE TABLE notes (x TEXT)")
    before = path.read_bytes()
    with pytest.raises(IndexStoreError, match="not a Viewfinder index"):
        IndexStore(path, create=False)
    assert path.read_bytes() == before


def test_a_url_password_is_never_shown(tmp_path):
    from viewfinder.storage.database import masked_url

    assert (
        masked_url("postgresql+psycopg://user:hunter2@db:5432/vf")
        == "postgresql+psycopg://user:***@db:5432/vf"
    )


# -- what every backend stores alike ----------------------------------------------------------
#: Ids no image can have: PostgreSQL's text types refuse NUL, no driver encodes a lone
#: surrogate (Python's name for an undecodable byte of a file name), and the column holds
#: 1024 characters.
UNSTORABLE_IDS = ["\x00", "a\x00b", "bad\udcff", "x" * 1025, ""]


@pytest.mark.parametrize("image_id", UNSTORABLE_IDS)
def test_a_lookup_of_an_id_no_image_can_have_finds_nothing(store, image_id):
    _add(store, [make_entry("a", [1, 2])])
    generation = store.generation()
    assert store.get_image(image_id) is None
    assert store.thumbnail(image_id) is None
    assert store.delete_image(image_id) is False
    assert store.get_meta(image_id) is None
    assert store.generation() == generation and store.live_image_ids() == {"a"}


@pytest.mark.parametrize("image_id", UNSTORABLE_IDS)
def test_an_image_no_backend_can_store_is_refused_and_nothing_is_written(store, image_id):
    _add(store, [make_entry("a", [1, 2])])
    before = _snapshot(store)
    with pytest.raises(ValueError, match="cannot be stored"):
        _add(store, [make_entry("b", [3]), make_entry(image_id, [4])])
    assert _snapshot(store) == before


@pytest.mark.parametrize(
    "fields",
    [
        {"source_path": "/data/a\x00.jpg"},
        {"source_path": "/data/\udcff.jpg"},
        {"metadata": {"score": float("nan")}},
        {"metadata": {"x": [float("inf")]}},
        {"metadata": {"when": datetime(2020, 1, 1)}},
    ],
)
def test_a_record_no_backend_can_store_is_refused(store, fields):
    with pytest.raises(ValueError, match="cannot be stored|not storable JSON"):
        _add(store, [make_entry("a", [1], **fields)])
    assert store.count_images() == 0


def test_the_longest_id_and_any_unicode_in_metadata_round_trip(store):
    longest = "é" * 1024
    metadata = {
        "nul": "a\x00b",
        "emoji": "📷",
        "big": 2**70,
        "tiny": 5e-324,
        "nested": {"list": [1, None, True]},
    }
    _add(store, [make_entry(longest, [1], metadata=metadata, source_path="/données/é.jpg")])
    record = store.get_image(longest)
    assert (
        record.image_id == longest
        and record.metadata == metadata
        and record.source_path == "/données/é.jpg"
    )


@pytest.mark.parametrize(
    "offset, limit", [(2**63, 10), (10**30, 10), (0, 10**30), (2**63 - 1, 2**63 - 1)]
)
def test_pages_past_any_sql_integer_are_empty_or_whole(store, offset, limit):
    _add(store, random_entries(3, NUM_WORDS, seed=1))
    assert [r.image_id for r in store.list_images(offset, limit)] == (
        ["img0", "img1", "img2"] if offset == 0 else []
    )
    assert store.count_changes_since(10**30) == (0, 0) and store.deleted_since(10**30).size == 0
    assert store.image_rows(after_pk=10**30).pks.size == 0


def test_a_negative_page_is_refused(store):
    with pytest.raises(ValueError, match="negative"):
        store.list_images(-1, 10)


def test_meta_values_no_backend_can_store_are_refused(store):
    with pytest.raises(ValueError, match="cannot be stored"):
        store.set_meta("note", "a\x00b")
    assert store.get_meta("note") is None


def test_two_stores_creating_one_index_at_once_both_succeed(index_location):
    """Two processes (here threads, each with its own engine) opening a new index together:
    the tables, the schema version and the first generation are each made once."""
    import threading

    stores, errors = [], []
    barrier = threading.Barrier(4)

    def create():
        barrier.wait()
        try:
            store = IndexStore(index_location)
            store.set_meta("opened", "yes")
            stores.append(store)
        except BaseException as exc:  # noqa: BLE001 — reported below
            errors.append(exc)

    threads = [threading.Thread(target=create) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert not errors, errors
    assert (
        stores[0].get_meta("schema_version") == str(SCHEMA_VERSION) and stores[0].generation() == 4
    )
    for store in stores:
        store.close()


def test_concurrent_adds_of_one_id_and_deletes_leave_one_consistent_index(index_location):
    """Four stores (as four processes would) add, replace and delete the same ids at once:
    every write is serialised by the generation, so each id has at most one live row, and
    the document frequencies match the images that are live."""
    import threading

    stores = [IndexStore(index_location) for _ in range(4)]
    errors: list[BaseException] = []
    barrier = threading.Barrier(len(stores))

    def work(n: int, store: IndexStore) -> None:
        barrier.wait()
        try:
            for i in range(12):
                image_id = f"shared{i % 3}"
                _add(store, [make_entry(image_id, [n, 10 + i, 40 + (i * n) % 30])])
                if (i + n) % 4 == 0:
                    store.delete_image(f"shared{(i + 1) % 3}")
        except BaseException as exc:  # noqa: BLE001 — reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(n, s)) for n, s in enumerate(stores)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert not errors, errors
    store = stores[0]
    live = _live_rows(store)
    assert len(live) == len({image_id for _, image_id in live}), live  # one live row per id
    assert store.generation() >= 48
    words = {pk: ws for pk, ws in store.iter_image_words()}
    assert sorted(words) == sorted(pk for pk, _ in live)
    expected = np.zeros(NUM_WORDS, np.int64)
    for ws in words.values():
        expected[np.unique(ws)] += 1
    np.testing.assert_array_equal(_all_df(store), expected)
    for s in stores:
        s.close()


def test_times_come_back_in_utc_whatever_the_session_time_zone(backend, index_location):
    """PostgreSQL answers `timestamptz` in the session's zone (here Tokyo's), SQLite without
    a zone."""
    location = (
        index_location
        if backend == "sqlite"
        else index_location + "?options=-c%20timezone%3DAsia/Tokyo"
    )
    store = IndexStore(location)
    before = datetime.now(timezone.utc)
    _add(store, [make_entry("a", [1])])
    added = store.get_image("a").added_at
    assert added.utcoffset() == timedelta(0) and added.tzinfo is not None
    assert abs((added - before).total_seconds()) < 60
    assert store.list_images()[0].added_at == added
    store.close()


def test_the_names_defined_beside_the_store_are_still_importable_from_it():
    from viewfinder.storage import index_reader, index_store, migrations

    assert index_store.IndexReader is index_reader.IndexReader
    assert index_store.StoredWeighting is index_reader.StoredWeighting
    assert index_store.ImageRows is index_reader.ImageRows
    assert index_store.EPOCH_KEY == index_reader.EPOCH_KEY
    assert SCHEMA_VERSION == migrations.SCHEMA_VERSION
    assert not migrations.is_upgradable(SCHEMA_VERSION)
    assert all(migrations.is_upgradable(v) for v in range(2, SCHEMA_VERSION))


def _occurrence_values(store: IndexStore, words: np.ndarray, field: str) -> dict:
    """(word, pk) → that posting's `field` values (`signatures` or `geometry`) in order."""
    read = store.read_postings(words)
    values = getattr(read, field)
    assert values is not None
    offsets = np.r_[0, np.cumsum(read.tfs, dtype=np.int64)]
    return {
        (int(words[w]), int(pk)): values[offsets[j] : offsets[j + 1]].tolist()
        for j, (w, pk) in enumerate(zip(read.word_index, read.image_pks, strict=True))
    }


def test_geometry_codes_travel_with_the_signatures_through_compaction(store):
    """Each occurrence's angle and scale code is stored beside its signature, in the same
    order, across segments, deletes and compaction; a word with a segment that has no codes
    loses them."""
    rng = np.random.default_rng(21)
    entries = [
        replace(
            e,
            signatures=rng.integers(0, 2**63, e.words.size, dtype=np.uint64),
            geometry=rng.integers(0, 2**16, e.words.size, dtype=np.uint16),
        )
        for e in random_entries(10, NUM_WORDS, seed=21)
    ]
    pks = _add(store, entries[:6]) + _add(store, entries[6:])
    words = np.arange(NUM_WORDS)
    expected = {}
    for entry, pk in zip(entries, pks, strict=True):
        for w in np.unique(entry.words):
            keep = entry.words == w
            expected[(int(w), pk)] = (
                entry.signatures[keep].tolist(),
                entry.geometry[keep].tolist(),
            )

    def stored() -> dict:
        signatures = _occurrence_values(store, words, "signatures")
        geometry = _occurrence_values(store, words, "geometry")
        return {key: (signatures[key], geometry[key]) for key in signatures}

    assert stored() == expected
    assert store.delete_image(entries[2].image_id)
    store.compact()
    assert stored() == {k: v for k, v in expected.items() if k[1] != pks[2]}
    _add(store, [replace(random_entries(1, NUM_WORDS, seed=22)[0], image_id="plain")])
    assert store.read_postings(words).geometry is None  # one row without codes
    store.compact()
    assert store.read_postings(words).geometry is None
    assert store.read_postings(words).signatures is None


def test_a_version_6_index_gains_hub_factors_and_keeps_its_weighting(tmp_path):
    """Schema 6 had no `weighting.hub_factors`: the upgrade adds it, the frozen weighting
    stays, and the factors are stored with it from the next write on."""
    path = tmp_path / "index.sqlite"
    store = IndexStore(path)
    _add(store, random_entries(4, NUM_WORDS, seed=5))
    stored = store.freeze_weighting(
        NUM_WORDS, lambda df, n: np.ones(df.size, np.float32), lambda w, i: (1.0, 1.0)
    )
    store.close()
    with sqlite3.connect(path) as conn:
        conn.execute("ALTER TABLE weighting DROP COLUMN hub_factors")
        conn.execute("UPDATE meta SET value = '6' WHERE key = 'schema_version'")
    store = IndexStore(path, create=False, upgrade=True)
    assert store.get_meta("schema_version") == str(SCHEMA_VERSION)
    upgraded = store.stored_weighting()
    assert upgraded is not None and upgraded.hub_factors is None
    np.testing.assert_array_equal(upgraded.idf, stored.idf)
    before = store.generation()
    store.store_hub_factors(np.array([1.0, 1.5, 2.0, 1.0, 3.0], np.float32))
    assert store.generation() == before + 1 and store.epoch() == store.generation()
    np.testing.assert_array_equal(store.stored_weighting().hub_factors, [1.0, 1.5, 2.0, 1.0, 3.0])
    store.close()


def test_hub_factors_need_a_frozen_weighting_and_a_new_one_clears_them(tmp_path):
    store = IndexStore(tmp_path / "index.sqlite")
    _add(store, random_entries(3, NUM_WORDS, seed=6))
    with pytest.raises(IndexStoreError, match="prepare"):
        store.store_hub_factors(np.ones(4, np.float32))
    freeze = (lambda df, n: np.ones(df.size, np.float32), lambda w, i: (1.0, 1.0))
    store.freeze_weighting(NUM_WORDS, *freeze)
    store.store_hub_factors(np.full(4, 2.0, np.float32))
    assert store.stored_weighting().hub_factors is not None
    store.freeze_weighting(NUM_WORDS, *freeze)  # measured on the old weighting: dropped
    assert store.stored_weighting().hub_factors is None
    store.close()
