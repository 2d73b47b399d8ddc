"""The inverted file: grouping postings, segments, document frequencies, compaction."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
from sqlalchemy import func, select

from viewfinder.storage import inverted_file
from viewfinder.storage.database import open_engine
from viewfinder.storage.schema import postings


def _naive_group(pks: np.ndarray, words: np.ndarray) -> dict[int, list[tuple[int, int]]]:
    """word → [(pk, count)] sorted by pk, by a plain loop."""
    counts: dict[int, dict[int, int]] = defaultdict(dict)
    for pk, w in zip(pks.tolist(), words.tolist(), strict=True):
        counts[w][pk] = counts[w].get(pk, 0) + 1
    return {w: sorted(c.items()) for w, c in counts.items()}


def _as_dict(unique_words, offsets, pks, tfs) -> dict[int, list[tuple[int, int]]]:
    return {
        int(w): list(
            zip(
                pks[offsets[i] : offsets[i + 1]].tolist(),
                tfs[offsets[i] : offsets[i + 1]].tolist(),
                strict=True,
            )
        )
        for i, w in enumerate(unique_words)
    }


@pytest.mark.parametrize(
    "seed, n, max_pk, max_word",
    [
        (0, 1, 5, 5),
        (1, 50, 3, 10),
        (2, 5000, 40, 300),
        (3, 20000, 2**31 - 1, 10**6),
        (4, 3000, 2, 2),
    ],
)
def test_group_postings_matches_a_naive_loop(seed, n, max_pk, max_word):
    rng = np.random.default_rng(seed)
    pks = rng.integers(1, max_pk + 1, n)
    words = rng.integers(0, max_word + 1, n)
    g = inverted_file.group_postings(pks, words)
    unique_words, offsets, out_pks, tfs = g.words, g.offsets, g.pks, g.tfs
    assert out_pks.dtype == np.int32 and tfs.dtype == np.uint16
    assert (
        offsets.shape == (unique_words.size + 1,)
        and offsets[0] == 0
        and offsets[-1] == out_pks.size
    )
    assert np.all(np.diff(unique_words) > 0)
    for i in range(unique_words.size):  # images ascending within a word
        assert np.all(np.diff(out_pks[offsets[i] : offsets[i + 1]]) > 0)
    assert _as_dict(unique_words, offsets, out_pks, tfs) == _naive_group(pks, words)
    assert int(tfs.sum()) == n


def _rows_of(tfs_per_row: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    tfs = np.array([t for row in tfs_per_row for t in row], np.uint16)
    return tfs, np.cumsum([0] + [len(row) for row in tfs_per_row])


@pytest.mark.parametrize(
    "tfs_per_row",
    [
        [[1]],
        [[1, 2, 3], [5]],
        [[255, 1]],  # 255 still fits a byte
        [[256]],  # one count past a byte makes the row two bytes per count
        [[1, 300, 2], [2, 5, 9], [65535, 1], [4]],
        [[7, 7], [1000, 1000]],
    ],
)
def test_term_counts_take_one_byte_where_they_fit_and_decode_exactly(tfs_per_row):
    tfs, offsets = _rows_of(tfs_per_row)
    blobs = inverted_file.encode_tfs(tfs, offsets)
    assert [len(b) for b in blobs] == [
        len(row) * (1 if max(row) <= 255 else 2) for row in tfs_per_row
    ]
    counts = [len(row) for row in tfs_per_row]
    back = inverted_file.decode_tfs(blobs, counts)
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, tfs)
    # Any subset of rows, in any order, decodes on its own.
    order = list(range(len(blobs)))[::-1]
    np.testing.assert_array_equal(
        inverted_file.decode_tfs([blobs[i] for i in order], [counts[i] for i in order]),
        np.concatenate([tfs_per_row[i] for i in order]),
    )


def test_random_term_count_rows_round_trip():
    rng = np.random.default_rng(11)
    rows = [
        rng.integers(1, rng.choice([3, 256, 257, 65536]), rng.integers(1, 40)).tolist()
        for _ in range(300)
    ]
    tfs, offsets = _rows_of(rows)
    np.testing.assert_array_equal(
        inverted_file.decode_tfs(inverted_file.encode_tfs(tfs, offsets), [len(r) for r in rows]),
        tfs,
    )
    assert inverted_file.encode_tfs(np.zeros(0, np.uint16), np.array([0])) == []
    assert inverted_file.decode_tfs([], []).size == 0


def test_a_term_count_past_a_byte_survives_the_segment_and_compaction(engine):
    pks = np.r_[np.full(300, 4), [5, 6]]
    words = np.r_[np.full(300, 2), [2, 3]]
    _write(engine, 1, pks, words)
    _write(engine, 2, np.array([9]), np.array([2]))
    expected = {2: [(4, 300), (5, 1), (9, 1)], 3: [(6, 1)]}
    assert _read(engine, np.arange(5)) == expected
    with engine.begin() as conn:
        inverted_file.compact(conn, np.array([4, 5, 6, 9]))
    assert _read(engine, np.arange(5)) == expected


def test_group_postings_of_nothing():
    g = inverted_file.group_postings(np.zeros(0, np.int64), np.zeros(0, np.int64))
    unique_words, offsets, pks, tfs = g.words, g.offsets, g.pks, g.tfs
    assert unique_words.size == 0 and pks.size == 0 and tfs.size == 0
    np.testing.assert_array_equal(offsets, [0])


def test_group_postings_saturates_term_counts():
    pks = np.full(70_000, 3)
    words = np.full(70_000, 9)
    g = inverted_file.group_postings(pks, words)
    unique_words, out_pks, tfs = g.words, g.pks, g.tfs
    assert unique_words.tolist() == [9] and out_pks.tolist() == [3] and tfs.tolist() == [65535]


@pytest.fixture
def engine(index_location):
    """The tables of a new index on each backend."""
    e = open_engine(index_location)
    yield e
    e.dispose()


def _write(engine, segment: int, pks: np.ndarray, words: np.ndarray) -> None:
    with engine.begin() as conn:
        inverted_file.write_segment(conn, segment, inverted_file.group_postings(pks, words))


def _read(engine, words) -> dict[int, list[tuple[int, int]]]:
    words = np.asarray(words, np.int64)
    with engine.connect() as conn:
        read = inverted_file.read_postings(conn, words)
    word_index, pks, tfs = read.word_index, read.image_pks, read.tfs
    assert word_index.dtype == np.int32 and pks.dtype == np.int32 and tfs.dtype == np.uint16
    out: dict[int, list[tuple[int, int]]] = defaultdict(list)
    for i, pk, tf in zip(word_index.tolist(), pks.tolist(), tfs.tolist(), strict=True):
        out[int(words[i])].append((pk, tf))
    return {w: sorted(v) for w, v in out.items()}


def test_one_row_per_word_and_segment(engine, sql_path):
    rng = np.random.default_rng(5)
    pks, words = rng.integers(1, 20, 400), rng.integers(0, 50, 400)
    _write(engine, 1, pks, words)
    with engine.connect() as conn:
        rows = conn.execute(select(postings.c.word_id, postings.c.segment_id)).all()
    assert sorted(r[0] for r in rows) == sorted(set(words.tolist()))
    assert {r[1] for r in rows} == {1}


def test_postings_read_back_per_word(engine, sql_path):
    rng = np.random.default_rng(6)
    pks, words = rng.integers(1, 30, 2000), rng.integers(0, 200, 2000)
    _write(engine, 1, pks, words)
    expected = _naive_group(pks, words)
    query = np.array([3, 0, 199, 57, 1000], np.int64)  # 1000 is not in the index
    assert _read(engine, query) == {w: expected[w] for w in query.tolist() if w in expected}


def test_read_postings_word_index_refers_to_query_positions(engine, sql_path):
    _write(engine, 1, np.array([1, 2, 2]), np.array([10, 10, 20]))
    with engine.connect() as conn:
        read = inverted_file.read_postings(conn, np.array([20, 99, 10]))
    word_index, pks, tfs = read.word_index, read.image_pks, read.tfs
    got = sorted(zip(word_index.tolist(), pks.tolist(), tfs.tolist(), strict=True))
    assert got == [(0, 2, 1), (2, 1, 1), (2, 2, 1)]


def test_read_postings_of_unknown_or_no_words(engine, sql_path):
    with engine.connect() as conn:
        for words in (np.zeros(0, np.int64), np.array([1, 2, 3])):
            read = inverted_file.read_postings(conn, words)
            assert read.word_index.size == read.image_pks.size == read.tfs.size == 0


def test_read_postings_spans_segments_and_chunks(engine, sql_path, monkeypatch):
    monkeypatch.setattr(inverted_file, "_IN_CHUNK", 7)
    rng = np.random.default_rng(7)
    batches = [
        (rng.integers(10 * s + 1, 10 * s + 10, 300), rng.integers(0, 40, 300)) for s in range(3)
    ]
    for s, (pks, words) in enumerate(batches, start=1):
        _write(engine, s, pks, words)
    expected = _naive_group(
        np.concatenate([b[0] for b in batches]), np.concatenate([b[1] for b in batches])
    )
    assert _read(engine, np.arange(40)) == expected
    with engine.connect() as conn:
        assert inverted_file.num_segments(conn) == 3


@pytest.mark.parametrize("words_per_pass", [50_000, 3])
def test_document_frequencies_count_live_images_over_segments(engine, words_per_pass):
    batches = [
        (np.array([1, 1, 2, 2, 2]), np.array([3, 5, 3, 3, 9])),
        (np.array([4, 6]), np.array([5, 3])),
    ]
    for s, (pks, words) in enumerate(batches, start=1):
        _write(engine, s, pks, words)
    with engine.connect() as conn:
        df = inverted_file.document_frequencies(conn, 12, np.array([1, 2, 4, 6]), words_per_pass)
        np.testing.assert_array_equal(df, [0, 0, 0, 3, 0, 2, 0, 0, 0, 1, 0, 0])
        # Images 2 and 6 deleted; pks past the live ones count as deleted too.
        df = inverted_file.document_frequencies(conn, 12, np.array([1, 4]), words_per_pass)
        np.testing.assert_array_equal(df, [0, 0, 0, 1, 0, 2, 0, 0, 0, 0, 0, 0])


def test_document_frequencies_of_an_empty_index(engine):
    with engine.connect() as conn:
        np.testing.assert_array_equal(
            inverted_file.document_frequencies(conn, 4, np.array([1, 2])), np.zeros(4)
        )
        _write(engine, 1, np.array([1]), np.array([2]))
    with engine.connect() as conn:
        np.testing.assert_array_equal(
            inverted_file.document_frequencies(conn, 4, np.array([], np.int64)), np.zeros(4)
        )


@pytest.mark.parametrize(
    "words_per_pass, bytes_per_pass", [(200_000, 256 << 20), (7, 256 << 20), (200_000, 40)]
)
def test_compact_merges_segments_and_drops_dead_images(
    engine, sql_path, words_per_pass, bytes_per_pass
):
    rng = np.random.default_rng(8)
    batches = [
        (rng.integers(10 * s + 1, 10 * s + 10, 400), rng.integers(0, 60, 400)) for s in range(4)
    ]
    for s, (pks, words) in enumerate(batches, start=1):
        _write(engine, s, pks, words)
    all_pks = np.concatenate([b[0] for b in batches])
    all_words = np.concatenate([b[1] for b in batches])
    live = np.array(sorted(set(all_pks.tolist()) - {3, 15, 22, 39}), np.int64)
    with engine.begin() as conn:
        inverted_file.compact(
            conn, live, words_per_pass=words_per_pass, bytes_per_pass=bytes_per_pass
        )
    keep = np.isin(all_pks, live)
    expected = _naive_group(all_pks[keep], all_words[keep])
    assert _read(engine, np.arange(60)) == expected
    with engine.connect() as conn:
        assert inverted_file.num_segments(conn) == 1
        rows = conn.execute(select(postings.c.word_id, postings.c.image_pks)).all()
    assert sorted(r[0] for r in rows) == sorted(expected)  # one row per word, none empty
    for _, blob in rows:
        assert np.all(np.diff(np.frombuffer(blob, np.int32)) > 0)


def test_word_ranges_cover_every_word_within_both_budgets(engine):
    _write(engine, 1, np.array([1, 2, 3, 1, 1, 2]), np.array([0, 0, 0, 4, 9, 30]))
    _write(engine, 2, np.array([5]), np.array([4]))
    with engine.connect() as conn:
        assert inverted_file._word_ranges(conn, 100, 1 << 20) == [(0, 31)]
        assert inverted_file._word_ranges(conn, 10, 1 << 20) == [(0, 10), (30, 31)]
        # Blob bytes per word: 0 → 15 (3 images), 4 → 10 (two segments), 9 → 5, 30 → 5.
        # Word 0 alone exceeds 9 bytes and is a range of its own.
        assert inverted_file._word_ranges(conn, 100, 9) == [(0, 1), (4, 5), (9, 10), (30, 31)]
        assert inverted_file._word_ranges(conn, 100, 25) == [(0, 5), (9, 31)]


def test_compact_drops_images_above_the_largest_live_pk(engine, sql_path):
    _write(engine, 1, np.array([1, 2, 50, 50]), np.array([0, 1, 1, 2]))
    with engine.begin() as conn:
        inverted_file.compact(conn, np.array([1, 2], np.int64))
    assert _read(engine, [0, 1, 2]) == {0: [(1, 1)], 1: [(2, 1)]}


def test_compact_with_no_live_image_empties_the_inverted_file(engine, sql_path):
    _write(engine, 1, np.array([1, 2]), np.array([0, 1]))
    with engine.begin() as conn:
        inverted_file.compact(conn, np.zeros(0, np.int64))
        assert inverted_file.num_segments(conn) == 0
        assert conn.execute(select(func.count()).select_from(postings)).scalar_one() == 0


def test_compact_of_an_empty_inverted_file(engine, sql_path):
    with engine.begin() as conn:
        inverted_file.compact(conn, np.array([1, 2], np.int64))
        assert inverted_file.num_segments(conn) == 0


def test_in_chunks_gives_bounded_lists_of_python_ints(monkeypatch):
    values = np.arange(12, dtype=np.int64)
    chunks = list(inverted_file.in_chunks(values, 5))
    assert chunks == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9], [10, 11]]
    assert all(type(v) is int for chunk in chunks for v in chunk)
    monkeypatch.setattr(inverted_file, "_IN_CHUNK", 4)  # the default size, read at each call
    assert [len(chunk) for chunk in inverted_file.in_chunks(values)] == [4, 4, 4]
    assert list(inverted_file.in_chunks([])) == []
