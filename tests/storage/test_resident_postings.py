"""`ResidentPostings`: the inverted file in memory reads exactly what the SQL read returns,
on every backend, through adds, deletes and compaction; it catches up incrementally; its
Elias–Fano pk code round-trips."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np
import pytest
from synthetic_entries import make_entry, random_entries

from viewfinder.storage.elias_fano import pack_pks, unpack_pks
from viewfinder.storage.index_reader import IndexReader
from viewfinder.storage.index_store import IndexStore
from viewfinder.storage.inverted_file import Postings
from viewfinder.storage.resident_postings import (
    ResidentOptions,
    ResidentPostings,
)

NUM_WORDS = 120
FIELDS = ("word_index", "image_pks", "tfs", "signatures", "geometry")
#: Small ranges and no merging: several chunks per load, one part per catch-up.
NO_MERGE = ResidentOptions(words_per_pass=17, bytes_per_pass=3000, merge_ratio=0.0)


def _with_codes(entries, seed: int, geometry: bool = True):
    """`entries` with random signatures (and geometry codes, when `geometry`)."""
    rng = np.random.default_rng(seed)
    return [
        replace(
            e,
            signatures=rng.integers(0, 2**64, e.words.size, dtype=np.uint64),
            geometry=rng.integers(0, 2**16, e.words.size, dtype=np.uint16) if geometry else None,
        )
        for e in entries
    ]


def _add(store: IndexStore, entries) -> list[int]:
    return store.add_images(entries, [(1.0, 1.0)] * len(entries))


def _queries(seed: int = 0) -> list[np.ndarray]:
    """Word sets: every word, words absent from the index, unsorted subsets, none, and a
    repeated word (which refers to its last position, in SQL as in memory)."""
    rng = np.random.default_rng(seed)
    return [
        np.arange(NUM_WORDS),
        np.array([NUM_WORDS + 5, 10**6, -3]),
        rng.permutation(NUM_WORDS + 10)[:40],
        np.array([7]),
        np.zeros(0, np.int64),
        rng.permutation(NUM_WORDS)[:25].astype(np.int32),
        np.array([5, 9, 5, 2**40]),
    ]


def assert_same(sql: Postings, memory: Postings) -> None:
    """Equal field by field: values, dtypes and order, None where the other is None."""
    for name in FIELDS:
        a, b = getattr(sql, name), getattr(memory, name)
        assert (a is None) == (b is None), name
        if a is not None:
            assert a.dtype == b.dtype, (name, a.dtype, b.dtype)
            np.testing.assert_array_equal(a, b, err_msg=name)


def _check(store: IndexStore, resident: ResidentPostings, queries=None) -> None:
    with store.read() as reader:
        assert resident.generation == reader.generation()
        for words in queries if queries is not None else _queries():
            assert_same(reader.read_postings(words), resident.read_postings(words))


def _load(store: IndexStore, options: ResidentOptions = NO_MERGE) -> ResidentPostings:
    with store.read() as reader:
        return ResidentPostings.load(reader, options)


def _refreshed(store: IndexStore, resident: ResidentPostings) -> ResidentPostings:
    with store.read() as reader:
        return resident.refreshed(reader)


@pytest.fixture
def reads(monkeypatch) -> list[tuple[int | None, int]]:
    """`(after_segment, rows read)` of every posting-row scan the readers make."""
    calls: list[tuple[int | None, int]] = []
    original = IndexReader.iter_posting_rows

    def recording(self, words_per_pass=50_000, after_segment=None, bytes_per_pass=None):
        count = 0
        for rows in original(self, words_per_pass, after_segment, bytes_per_pass):
            count += len(rows)
            yield rows
        calls.append((after_segment, count))

    monkeypatch.setattr(IndexReader, "iter_posting_rows", recording)
    return calls


# -- equality with the SQL read ---------------------------------------------------------
def test_an_empty_index_reads_nothing(store):
    resident = _load(store)
    assert resident.num_postings == 0 and resident.bytes_per_posting == 0.0
    _check(store, resident)
    assert_same(Postings.empty(), resident.read_postings(np.arange(5)))


def test_one_build_with_signatures_and_geometry(store, sql_path):
    _add(store, _with_codes(random_entries(40, NUM_WORDS, seed=1), seed=1))
    resident = _load(store)
    _check(store, resident)
    assert resident.read_postings(np.arange(NUM_WORDS)).geometry is not None


def test_several_segments_deletes_and_replacements(store, sql_path):
    rng = np.random.default_rng(2)
    resident = _load(store)
    for batch in range(4):
        entries = _with_codes(
            random_entries(12, NUM_WORDS, seed=10 + batch, prefix=f"b{batch}-"), 3
        )
        _add(store, entries)
        resident = _refreshed(store, resident)
        _check(store, resident, _queries(batch))
    assert store.num_segments() == 4
    assert store.delete_image("b1-3") and store.delete_image("b3-0")
    _add(store, _with_codes(random_entries(3, NUM_WORDS, seed=99, prefix="b0-"), 4))  # replaces
    resident = _refreshed(store, resident)
    _check(store, resident)  # deleted images keep their postings until a compaction
    fresh = _load(store, ResidentOptions(words_per_pass=int(rng.integers(1, 60))))
    _check(store, fresh)


def test_compaction_reloads_and_matches(store):
    _add(store, _with_codes(random_entries(20, NUM_WORDS, seed=5), seed=5))
    _add(store, _with_codes(random_entries(20, NUM_WORDS, seed=6, prefix="x"), seed=6))
    resident = _load(store)
    assert store.delete_image("img4") and store.delete_image("x7")
    store.compact()
    resident = _refreshed(store, resident)
    assert store.num_segments() == 1
    _check(store, resident)
    _add(store, _with_codes(random_entries(5, NUM_WORDS, seed=7, prefix="y"), seed=7))
    _check(store, _refreshed(store, resident))


def test_without_signatures_and_mixed_segments(store):
    """Rows without signatures (or with signatures but no geometry) make a read covering
    them return None for those fields, as SQL does, before and after a compaction."""
    _add(store, random_entries(10, NUM_WORDS, seed=8, prefix="plain"))
    resident = _load(store)
    _check(store, resident)
    assert resident.read_postings(np.arange(NUM_WORDS)).signatures is None
    _add(store, _with_codes(random_entries(10, NUM_WORDS, seed=9, prefix="sig"), 9, False))
    _add(store, _with_codes(random_entries(10, NUM_WORDS, seed=10, prefix="both"), 10))
    # A word only the images with codes have: its read keeps them.
    _add(store, _with_codes([make_entry("only", [NUM_WORDS + 1] * 3)], seed=11))
    for r in (_refreshed(store, resident), _load(store)):
        _check(store, r, [*_queries(), np.array([NUM_WORDS + 1])])
        assert r.read_postings(np.array([NUM_WORDS + 1])).geometry is not None
    store.compact()
    _check(store, _refreshed(store, resident), [*_queries(), np.array([NUM_WORDS + 1])])


def test_term_counts_past_a_byte(store):
    """Counts of 255 and more are escaped in memory and read back exactly."""
    entries = [
        make_entry("many", [3] * 300 + [4] * 255 + [5] * 254 + [6]),
        make_entry("more", [3] * 70_000 + [4]),
        make_entry("few", [3, 4, 5]),
    ]
    _add(store, _with_codes(entries, seed=12))
    resident = _load(store)
    _check(store, resident)
    read = resident.read_postings(np.array([3, 4, 5, 6]))
    assert sorted(read.tfs.tolist()) == [1, 1, 1, 1, 1, 254, 255, 300, 65535]


def test_sql_rows_come_by_word_then_segment_whatever_the_query_order(store, sql_path):
    for batch in range(3):
        _add(store, random_entries(6, 30, seed=20 + batch, prefix=f"s{batch}-"))
    with store.engine.connect() as conn:
        table = conn.exec_driver_sql(
            "SELECT word_id, image_pks FROM postings ORDER BY word_id, segment_id"
        ).all()
    words = np.array([29, 3, 17, 0, 8])
    with store.read() as reader:
        read = reader.read_postings(words)
        rows = [r for chunk in reader.iter_posting_rows(7) for r in chunk]
        budget = [len(c) for c in reader.iter_posting_rows(10, bytes_per_pass=200)]
    assert [(r[0], bytes(r[1])) for r in rows] == [(w, bytes(b)) for w, b in table]
    assert sum(budget) == len(rows) and len(budget) > 3  # ranges sized to about 200 bytes
    chosen = b"".join(bytes(b) for w, b in table if w in set(words.tolist()))
    np.testing.assert_array_equal(read.image_pks, np.frombuffer(chosen, "<i4"))
    assert np.all(np.diff(words[read.word_index]) >= 0)


# -- catching up ------------------------------------------------------------------------
def test_refreshed_is_the_same_object_when_nothing_was_written(store, reads):
    _add(store, random_entries(5, NUM_WORDS, seed=30))
    resident = _load(store)
    assert _refreshed(store, resident) is resident
    assert reads == [(None, reads[0][1])]  # the load's scan only


def test_refreshed_reads_only_the_new_segments(store, reads):
    first = _with_codes(random_entries(30, NUM_WORDS, seed=31), seed=31)
    _add(store, first)
    resident = _load(store)
    generation = resident.generation
    batch = _with_codes(random_entries(4, NUM_WORDS, seed=32, prefix="new"), seed=32)
    _add(store, batch)
    reads.clear()
    newer = _refreshed(store, resident)
    distinct_words = len(np.unique(np.concatenate([e.words for e in batch])))
    assert reads == [(generation, distinct_words)]  # one row per word of the new segment
    assert len(newer.parts) == 2 and newer.parts[0] is resident.parts[0]
    assert newer.parts[1].num_postings == sum(len(np.unique(e.words)) for e in batch)
    _check(store, newer)
    assert store.delete_image("img2")  # a write without postings: nothing more to hold
    reads.clear()
    after_delete = _refreshed(store, newer)
    assert reads == [(newer.generation, 0)] and after_delete.parts == newer.parts
    _check(store, after_delete)


def test_refreshed_reloads_after_a_compaction(store, reads):
    _add(store, random_entries(8, NUM_WORDS, seed=33))
    _add(store, random_entries(8, NUM_WORDS, seed=34, prefix="b"))
    resident = _load(store)
    store.delete_image("b1")
    store.compact()
    reads.clear()
    reloaded = _refreshed(store, resident)
    assert reads == [(None, reads[0][1])] and reloaded.epoch != resident.epoch
    _check(store, reloaded)


def test_a_new_weighting_and_hub_factors_cost_no_reload(store, reads):
    _add(store, random_entries(8, NUM_WORDS, seed=36))
    resident = _load(store)
    store.freeze_weighting(
        NUM_WORDS, lambda df, n: np.log1p(n / (1.0 + df)), lambda words, idf: (1.0, 1.0)
    )
    store.store_hub_factors(np.ones(8, np.float32))
    with store.read() as reader:
        assert reader.epoch() > resident.epoch == reader.postings_epoch()
    reads.clear()
    newer = _refreshed(store, resident)
    assert reads == [(resident.generation, 0)]  # the segments written since: none
    assert newer.parts == resident.parts and newer.epoch == resident.epoch
    _check(store, newer)
    store.compact()  # a rewrite of the rows: read again
    reads.clear()
    assert _refreshed(store, newer).epoch != newer.epoch and reads[0][0] is None


def test_a_reader_older_than_the_object_gets_a_full_load(store):
    _add(store, random_entries(8, NUM_WORDS, seed=35))
    with store.read() as old:
        old.generation()  # the transaction's snapshot starts here
        _add(store, random_entries(8, NUM_WORDS, seed=36, prefix="later"))
        newer = _load(store)
        rolled_back = newer.refreshed(old)
        assert rolled_back.generation == old.generation() < newer.generation
        for words in _queries():
            assert_same(old.read_postings(words), rolled_back.read_postings(words))


@pytest.mark.parametrize("options", [ResidentOptions(), ResidentOptions(max_parts=2)])
def test_parts_are_merged_in_memory(store, reads, options):
    resident = _load(store, replace(options, words_per_pass=23, bytes_per_pass=2000))
    counts = []
    for batch in range(9):
        size = [20, 2, 2, 1, 6, 1, 1, 1, 12][batch]
        _add(
            store,
            _with_codes(
                random_entries(size, NUM_WORDS, seed=40 + batch, prefix=f"m{batch}"), batch
            ),
        )
        resident = _refreshed(store, resident)
        counts.append(len(resident.parts))
        _check(store, resident, _queries(batch))
    assert max(counts) <= options.max_parts and max(counts) >= 2
    assert any(b <= a for a, b in zip(counts, counts[1:], strict=False))  # some were merged
    assert all(after is not None for after, _ in reads[1:])  # never read again from SQL


# -- memory -----------------------------------------------------------------------------
def test_arrays_are_read_only_and_concurrent_reads_agree(store):
    _add(store, _with_codes(random_entries(30, NUM_WORDS, seed=50), seed=50))
    resident = _load(store)
    for part in resident.parts:
        for value in vars(part).values():
            if isinstance(value, np.ndarray):
                assert not value.flags.writeable
    words = [np.random.default_rng(s).permutation(NUM_WORDS)[:30] for s in range(16)]
    expected = [resident.read_postings(w) for w in words]
    with ThreadPoolExecutor(4) as pool:
        for want, got in zip(expected, pool.map(resident.read_postings, words * 4), strict=False):
            assert_same(want, got)


def test_memory_is_reported_and_compact(store):
    rng = np.random.default_rng(51)
    entries = [make_entry(f"d{i}", rng.integers(0, 40, 200)) for i in range(300)]
    _add(store, _with_codes(entries, seed=51))
    resident = _load(store)
    memory = resident.memory()
    assert set(memory) == {"image_pks", "tfs", "signatures", "geometry", "directory"}
    assert resident.nbytes == sum(memory.values())
    assert resident.bytes_per_posting == resident.nbytes / resident.num_postings
    assert memory["image_pks"] < 1.0 * resident.num_postings  # dense rows: bits, not 4 bytes
    assert memory["tfs"] == resident.num_postings  # no count past 254


# -- the pk code --------------------------------------------------------------------------
@pytest.mark.parametrize(
    "rows",
    [
        [[1]],
        [[2**31 - 1]],
        [[0]],
        [[0, 2**31 - 1]],
        [[1, 2, 2**31 - 2, 2**31 - 1]],
        [list(range(1, 5001))],  # a long run: no low bits
        [list(range(100, 70_000, 7))],
        [[], [5], [], [3, 9]],  # empty rows take no byte
        [[5, 5, 6]],  # equal pks are allowed by the code (rows never hold them)
    ],
)
def test_pk_code_round_trips_on_edge_cases(rows):
    _round_trip(rows)


def test_pk_code_round_trips_on_random_rows_and_subsets():
    rng = np.random.default_rng(60)
    rows = []
    for _ in range(300):
        universe = int(rng.choice([2, 50, 10_000, 2**31 - 1]))
        n = int(rng.integers(0, min(universe, 400)))
        rows.append(np.sort(rng.choice(universe, n, replace=False)).tolist())
    _round_trip(rows)
    pks = np.concatenate([np.asarray(r, np.int64) for r in rows])
    lengths = np.array([len(r) for r in rows])
    width, offsets, stream = pack_pks(pks, lengths)
    pick = np.sort(rng.choice(len(rows), 40, replace=False))
    got = unpack_pks(stream, width[pick], offsets[pick], offsets[pick + 1], lengths[pick])
    assert got.tolist() == [pk for i in pick for pk in rows[i]]


def _round_trip(rows: list[list[int]]) -> None:
    pks = np.array([pk for r in rows for pk in r], np.int64)
    lengths = np.array([len(r) for r in rows], np.int64)
    width, offsets, stream = pack_pks(pks, lengths)
    assert width.dtype == np.uint8 and width.max(initial=0) <= 24
    assert offsets.shape == (len(rows) + 1,) and stream.size == offsets[-1] + 4
    got = unpack_pks(stream, width, offsets[:-1], offsets[1:], lengths)
    assert got.dtype == np.int32 and got.tolist() == pks.tolist()
    for r, n, w in zip(rows, lengths.tolist(), width.tolist(), strict=True):
        if n:  # n low parts, n + (last >> width) high bits, a byte's rounding for each
            assert 8 * (offsets[1] - offsets[0]) <= n * (w + 1) + (r[-1] >> w) + 14
            assert w == 24 or r[-1] >> w < 2 * n  # so at most 3 + width bits a pk
        offsets = offsets[1:]


@pytest.mark.parametrize("rows", [[[3, 2]], [[-1, 4]]])
def test_pk_code_refuses_descending_or_negative_pks(rows):
    with pytest.raises(ValueError):
        pack_pks(np.array(rows[0]), np.array([len(rows[0])]))
