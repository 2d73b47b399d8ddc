"""The inverted file: visual word → packed posting arrays, and the document frequencies
counted from them.

Each write batch becomes a *segment*: one row per word it contains, holding the images
(`int32`, ascending), term counts (`uint8`, or `uint16` for a row with a count past 255:
see `encode_tfs`) and, when the vocabulary has a Hamming embedding, each occurrence's
64-bit signature and, since schema 6, its 16-bit angle and scale code (`geometry`). A
query reads all segments of its words with one statement; `compact` merges segments and
drops deleted images.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from sqlalchemy import Connection, bindparam, delete, func, select, update

from viewfinder.storage.database import insert_many, sqlite_connection
from viewfinder.storage.schema import postings

#: Bound parameters per IN (...) list; well under every backend's limit.
_IN_CHUNK = 5000


def in_chunks(values: Sequence[int], size: int | None = None) -> Iterator[list[int]]:
    """`values` (ints, numpy's included) as consecutive lists of at most `size` Python ints
    (default `_IN_CHUNK`), each the bound parameters of one `IN (...)` list."""
    size = size or _IN_CHUNK
    for start in range(0, len(values), size):
        yield [int(v) for v in values[start : start + size]]


@dataclass(frozen=True)
class PostingLists:
    """Postings grouped by word, sorted by word then image: the postings of `words[i]`
    are `pks[offsets[i]:offsets[i+1]]` (`int32`) with term counts `tfs` (`uint16`).
    `signatures`, when present, is `(Σ tfs,) uint64`: each occurrence's Hamming signature,
    posting by posting; `geometry`, when present, `(Σ tfs,) uint16` in the same order."""

    words: np.ndarray
    offsets: np.ndarray
    pks: np.ndarray
    tfs: np.ndarray
    signatures: np.ndarray | None = None
    geometry: np.ndarray | None = None

    def occurrence_offsets(self) -> np.ndarray:
        """`(P+1,) int64`: the signatures of posting `j` are `signatures[o[j]:o[j+1]]`."""
        return np.concatenate([[0], np.cumsum(self.tfs, dtype=np.int64)])


@dataclass(frozen=True)
class Postings:
    """The postings of a query's words as flat `(P,)` arrays: `word_index` (into the
    query's words, `int32`), `image_pks` (`int32`), `tfs` (`uint16`); `signatures`
    `(Σ tfs,) uint64` posting by posting, or None when any posting read has none, and
    `geometry` `(Σ tfs,) uint16` likewise."""

    word_index: np.ndarray
    image_pks: np.ndarray
    tfs: np.ndarray
    signatures: np.ndarray | None = None
    geometry: np.ndarray | None = None

    @classmethod
    def empty(cls) -> Postings:
        return cls(
            np.zeros(0, np.int32),
            np.zeros(0, np.int32),
            np.zeros(0, np.uint16),
            np.zeros(0, np.uint64),
        )


def group_postings(
    image_pks: np.ndarray,
    words: np.ndarray,
    signatures: np.ndarray | None = None,
    geometry: np.ndarray | None = None,
) -> PostingLists:
    """Group per-keypoint `(image_pk, word)` pairs (`(N,)` int arrays, with their `(N,)
    uint64` signatures and `(N,) uint16` geometry codes when given) into postings sorted by
    word then image; within a posting the occurrences keep their keypoint order."""
    key = words.astype(np.int64) << 32 | image_pks.astype(np.int64)
    order = np.argsort(key, kind="stable")
    pairs, counts = np.unique(key[order], return_counts=True)
    pair_words = (pairs >> 32).astype(np.int64)
    pks = (pairs & 0xFFFFFFFF).astype(np.int32)
    unique_words, starts = np.unique(pair_words, return_index=True)
    offsets = np.append(starts, pair_words.size).astype(np.int64)
    if counts.size and counts.max() > 65535:  # a term count beyond uint16 is clipped
        counts, signatures, geometry = np.minimum(counts, 65535), None, None
    sorted_signatures = None if signatures is None else np.asarray(signatures, np.uint64)[order]
    sorted_geometry = None if geometry is None else np.asarray(geometry, np.uint16)[order]
    return PostingLists(
        unique_words, offsets, pks, counts.astype(np.uint16), sorted_signatures, sorted_geometry
    )


def encode_tfs(tfs: np.ndarray, offsets: np.ndarray) -> list[bytes]:
    """The `tfs` blob of each row: `(P,) int` term counts of the rows
    `tfs[offsets[i]:offsets[i+1]]` (`(R+1,) int`, no empty row), as `uint8` when every
    count of the row is below 256 (nearly every row: a word seldom recurs in an image) and
    as `uint16` otherwise. A row's length in images (its `image_pks` blob's bytes / 4)
    tells the two apart (`decode_tfs`)."""
    tfs = np.asarray(tfs)
    starts, ends = offsets[:-1], offsets[1:]
    wide = np.maximum.reduceat(tfs, starts) > 0xFF if tfs.size else np.zeros(0, bool)
    narrow_bytes = np.minimum(tfs, 0xFF).astype("u1").tobytes()
    wide_bytes = tfs.astype("<u2").tobytes()
    # Python ints for the slicing: numpy scalars cost more per row.
    return [
        wide_bytes[2 * a : 2 * b] if w else narrow_bytes[a:b]
        for a, b, w in zip(starts.tolist(), ends.tolist(), wide.tolist(), strict=True)
    ]


def decode_tfs(blobs: Sequence[bytes], counts: np.ndarray) -> np.ndarray:
    """Inverse of `encode_tfs`: the rows' blobs and `(R,) int` image counts →
    `(Σ counts,) uint16` term counts, row after row."""
    counts = np.asarray(counts, np.int64)
    lengths = np.fromiter(map(len, blobs), np.int64, count=len(blobs))
    wide = lengths != counts
    if not wide.any():
        return np.frombuffer(b"".join(blobs), "u1").astype(np.uint16)
    flags = wide.tolist()
    tfs = np.empty(int(counts.sum()), np.uint16)
    posting_wide = np.repeat(wide, counts)
    tfs[posting_wide] = np.frombuffer(
        b"".join(b for b, w in zip(blobs, flags, strict=True) if w), "<u2"
    )
    tfs[~posting_wide] = np.frombuffer(
        b"".join(b for b, w in zip(blobs, flags, strict=True) if not w), "u1"
    )
    return tfs


def recode_two_byte_tfs(conn: Connection, words_per_pass: int = 20_000) -> None:
    """Rewrite every row's `tfs` blob, `uint16` counts as schemas 2–4 wrote them, in the
    coding of `encode_tfs`; `words_per_pass` word ids at a time."""
    top = conn.execute(select(func.max(postings.c.word_id))).scalar_one()
    for lo in range(0, -1 if top is None else int(top) + 1, words_per_pass):
        rows = _rows_in_range(conn, lo, lo + words_per_pass, ("word_id", "segment_id", "tfs"))
        if not rows:
            continue
        counts = np.fromiter((len(r[2]) >> 1 for r in rows), np.int64, count=len(rows))
        blobs = encode_tfs(
            np.frombuffer(b"".join(r[2] for r in rows), "<u2"), np.r_[0, np.cumsum(counts)]
        )
        conn.execute(
            update(postings).where(
                postings.c.word_id == bindparam("w"), postings.c.segment_id == bindparam("s")
            ),
            [{"w": r[0], "s": r[1], "tfs": blob} for r, blob in zip(rows, blobs, strict=True)],
        )


def write_segment(conn: Connection, segment_id: int, lists: PostingLists) -> None:
    """Insert one segment (the output of `group_postings`)."""
    pk_bytes, tf_blobs = lists.pks.astype("<i4").tobytes(), encode_tfs(lists.tfs, lists.offsets)
    # Python ints for the slicing: numpy scalars cost more per row.
    words, bounds = lists.words.tolist(), lists.offsets.tolist()
    spans = list(zip(words, bounds[:-1], bounds[1:], tf_blobs, strict=True))
    occ = lists.occurrence_offsets()[lists.offsets].tolist()
    signatures = _occurrence_blobs(lists.signatures, "<u8", occ)
    geometry = _occurrence_blobs(lists.geometry, "<u2", occ)
    rows = [
        (w, segment_id, pk_bytes[4 * a : 4 * b], t, s, g)
        for (w, a, b, t), s, g in zip(spans, signatures, geometry, strict=True)
    ]
    insert_many(conn, postings, rows)


def _occurrence_blobs(values: np.ndarray | None, dtype: str, occ: list[int]) -> list:
    """Each row's slice `values[occ[i]:occ[i+1]]` as bytes of `dtype` (Nones when `values`
    is None)."""
    if values is None:
        return [None] * (len(occ) - 1)
    data, width = values.astype(dtype).tobytes(), np.dtype(dtype).itemsize
    return [data[width * c : width * e] for c, e in zip(occ[:-1], occ[1:], strict=True)]


def read_postings(conn: Connection, words: np.ndarray) -> Postings:
    """Postings of `words` (distinct ids); `word_index` refers to positions in `words`.

    Rows come in primary-key order, by ascending word id then ascending segment (whatever
    the order of `words`), and a row's postings by ascending image pk, so that the arrays,
    and the floating-point sums taken over them, are the same on every backend and plan.
    The blobs of all rows are joined once per column and viewed with `frombuffer` (the
    arrays are read-only); the signatures are None when any row read has none, and the
    geometry codes when any has none or no signatures."""
    position = {int(w): i for i, w in enumerate(words)}
    rows: list = []
    raw = sqlite_connection(conn)
    # Sorted, so that the chunks come one after the other in word order; an id past the
    # column's 32 bits (an error on PostgreSQL) has no row.
    ids = np.sort(np.asarray(words, np.int64))
    for chunk in in_chunks(ids[(ids >= -(2**31)) & (ids < 2**31)]):
        if raw is not None:
            # The DB-API cursor avoids SQLAlchemy's per-row overhead on the hot path. The
            # ORDER BY is the primary key's index order, which SQLite searches: no sort.
            marks = ",".join("?" * len(chunk))
            rows += raw.execute(
                "SELECT word_id, image_pks, tfs, signatures, geometry FROM postings "
                f"WHERE word_id IN ({marks}) ORDER BY word_id, segment_id",
                chunk,
            ).fetchall()
        else:
            rows += conn.execute(
                select(*_ROW_COLUMNS)
                .where(postings.c.word_id.in_(chunk))
                .order_by(postings.c.word_id, postings.c.segment_id)
            ).all()
    if not rows:
        return Postings.empty()
    pks = np.frombuffer(b"".join(r[1] for r in rows), "<i4")
    lengths = np.fromiter((len(r[1]) >> 2 for r in rows), np.int64, count=len(rows))
    tfs = decode_tfs([r[2] for r in rows], lengths)
    word_index = np.repeat(
        np.fromiter((position[r[0]] for r in rows), np.int32, count=len(rows)), lengths
    )
    signatures = geometry = None
    if all(r[3] is not None for r in rows):
        signatures = np.frombuffer(b"".join(r[3] for r in rows), "<u8")
        if all(r[4] is not None for r in rows):
            geometry = np.frombuffer(b"".join(r[4] for r in rows), "<u2")
    return Postings(word_index, pks, tfs, signatures, geometry)


#: The columns of a posting row as `read_postings` and `posting_rows` return them.
_ROW_COLUMNS = (
    postings.c.word_id,
    postings.c.image_pks,
    postings.c.tfs,
    postings.c.signatures,
    postings.c.geometry,
)


def posting_rows(
    conn: Connection, lo: int, hi: int, after_segment: int | None = None
) -> list[tuple[int, bytes, bytes, bytes | None, bytes | None]]:
    """The rows `(word_id, image_pks, tfs, signatures, geometry)` of the words
    `lo ≤ word_id < hi`, of the segments after `after_segment` alone when it is given, in
    primary-key order (ascending word id, then segment id): the order of `read_postings`."""
    raw = sqlite_connection(conn)
    if raw is not None:
        # SQLite walks the primary key's index for the range and the order, and tests
        # the segment on its entries before reading a row.
        segment = "" if after_segment is None else " AND segment_id > ?"
        return raw.execute(
            "SELECT word_id, image_pks, tfs, signatures, geometry FROM postings "
            f"WHERE word_id >= ? AND word_id < ?{segment} ORDER BY word_id, segment_id",
            (lo, hi) if after_segment is None else (lo, hi, after_segment),
        ).fetchall()
    query = select(*_ROW_COLUMNS).where(postings.c.word_id >= lo, postings.c.word_id < hi)
    if after_segment is not None:
        query = query.where(postings.c.segment_id > after_segment)
    return [
        tuple(r)
        for r in conn.execute(query.order_by(postings.c.word_id, postings.c.segment_id)).all()
    ]


def iter_posting_rows(
    conn: Connection,
    words_per_pass: int,
    after_segment: int | None = None,
    bytes_per_pass: int | None = None,
) -> Iterator[list]:
    """`posting_rows` of every word, as the non-empty lists of consecutive ranges of at
    most `words_per_pass` word ids, ascending; with `bytes_per_pass`, each range is sized
    from the bytes of blobs the previous one held to hold about that many."""
    top = conn.execute(select(func.max(postings.c.word_id))).scalar_one()
    lo, span = 0, words_per_pass
    while top is not None and lo <= top:
        rows = posting_rows(conn, lo, lo + span, after_segment)
        lo += span
        if rows:
            yield rows
        if bytes_per_pass:
            size = sum(len(r[1]) + len(r[2]) + len(r[3] or b"") + len(r[4] or b"") for r in rows)
            span = max(1, min(words_per_pass, span * bytes_per_pass // max(size, 1)))


def document_frequencies(
    conn: Connection, num_words: int, live_pks: np.ndarray, words_per_pass: int = 50_000
) -> np.ndarray:
    """df of every word `0 … num_words-1` over the images `live_pks` (`(n,) int`), as a
    dense `(num_words,) int64` array, counted from the postings (an image is in at most
    one posting of a word, whatever the segments). Reads the vocabulary in word-id ranges
    to bound memory: only the image arrays, never the signatures."""
    df = np.zeros(num_words, np.int64)
    live_pks = np.asarray(live_pks, np.int64)
    if not live_pks.size:
        return df
    is_live = _live_table(live_pks)
    for lo in range(0, num_words, words_per_pass):
        hi = min(lo + words_per_pass, num_words)
        rows = _rows_in_range(conn, lo, hi, ("word_id", "image_pks"))
        if not rows:
            continue
        word_all, pk_all, _ = _flat_postings(rows)
        live = _alive(pk_all, is_live)
        df[lo:hi] += np.bincount(word_all[live] - lo, minlength=hi - lo)[: hi - lo]
    return df


def _live_table(live_pks: np.ndarray) -> np.ndarray:
    """`(max pk + 1,) bool`: True at the pks of `live_pks`."""
    is_live = np.zeros(int(max(live_pks.max(initial=0), 0)) + 1, bool)
    is_live[live_pks] = True
    return is_live


def _alive(pks: np.ndarray, is_live: np.ndarray) -> np.ndarray:
    """`(P,) bool`: which of `pks` are live; pks past `is_live` belong to deleted images."""
    keep = np.zeros(pks.size, bool)
    known = pks < is_live.size
    keep[known] = is_live[pks[known]]
    return keep


def _rows_in_range(conn: Connection, lo: int, hi: int, columns: tuple[str, ...]) -> list:
    """`columns` of the posting rows of words `lo ≤ word_id < hi`."""
    raw = sqlite_connection(conn)
    if raw is not None:
        return raw.execute(
            f"SELECT {', '.join(columns)} FROM postings WHERE word_id >= ? AND word_id < ?",
            (lo, hi),
        ).fetchall()
    return list(
        conn.execute(
            select(*(postings.c[c] for c in columns)).where(
                postings.c.word_id >= lo, postings.c.word_id < hi
            )
        ).all()
    )


def _flat_postings(rows: Sequence[Sequence]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(P,) int64` words and `(P,) int32` image pks of `rows` (`word_id, image_pks, …`),
    posting by posting, and `(R,) int64` the rows' image counts."""
    lengths = np.fromiter((len(r[1]) >> 2 for r in rows), np.int64, count=len(rows))
    word_all = np.repeat(np.fromiter((r[0] for r in rows), np.int64, count=len(rows)), lengths)
    return word_all, np.frombuffer(b"".join(r[1] for r in rows), np.int32), lengths


def num_segments(conn: Connection) -> int:
    return int(conn.execute(select(func.count(func.distinct(postings.c.segment_id)))).scalar_one())


def compact(
    conn: Connection,
    live_pks: np.ndarray,
    segment_id: int = 0,
    words_per_pass: int = 200_000,
    bytes_per_pass: int = 256 << 20,
) -> None:
    """Merge every word's segments into one row and drop postings of images not in
    `live_pks` (`(n,) int` ascending). Processes the vocabulary in word-id ranges of at
    most `words_per_pass` words and about `bytes_per_pass` bytes of posting blobs (a word
    larger than that is a range of its own), which bounds memory whatever the size of the
    index. Signatures are kept for a word only when every segment of it has them, and so
    are geometry codes."""
    ranges = _word_ranges(conn, words_per_pass, bytes_per_pass)
    if not ranges:
        return
    is_live = _live_table(live_pks)
    for lo, hi in ranges:
        columns = ("word_id", "image_pks", "tfs", "signatures", "geometry")
        rows = _rows_in_range(conn, lo, hi, columns)
        if not rows:
            continue
        conn.execute(delete(postings).where(postings.c.word_id >= lo, postings.c.word_id < hi))
        # A word with any segment lacking signatures (or geometry) loses them: they would
        # not cover it. Columns kept: 3 (none), 4 (signatures), 5 (both).
        kept: dict[int, int] = {}
        for r in rows:
            width = 3 if r[3] is None else 4 if r[4] is None else 5
            kept[r[0]] = min(kept.get(r[0], 5), width)
        for width in (3, 4, 5):
            group = [r[:width] for r in rows if kept[r[0]] == width]
            _rewrite(conn, segment_id, is_live, group)
        del rows


def _word_ranges(conn: Connection, max_words: int, max_bytes: int) -> list[tuple[int, int]]:
    """Half-open word-id ranges `[lo, hi)` covering every word with postings, each of at
    most `max_words` ids and, unless one word alone exceeds it, `max_bytes` blob bytes."""
    size = (
        func.length(postings.c.image_pks)
        + func.length(postings.c.tfs)
        + func.coalesce(func.length(postings.c.signatures), 0)
        + func.coalesce(func.length(postings.c.geometry), 0)
    )
    rows = conn.execute(
        select(postings.c.word_id, func.sum(size))
        .group_by(postings.c.word_id)
        .order_by(postings.c.word_id)
    ).all()
    if not rows:
        return []
    words = np.fromiter((r[0] for r in rows), np.int64, count=len(rows))
    cumulative = np.cumsum(np.fromiter((r[1] for r in rows), np.int64, count=len(rows)))
    ranges, start = [], 0  # `start`: index into `words` of the range's first word
    while start < words.size:
        base = cumulative[start - 1] if start else 0
        # The words fitting the budget, at least one.
        end = max(int(np.searchsorted(cumulative, base + max_bytes, "right")), start + 1)
        end = min(end, int(np.searchsorted(words, words[start] + max_words)))
        ranges.append((int(words[start]), int(words[end - 1]) + 1))
        start = end
    return ranges


def _rewrite(
    conn: Connection, segment_id: int, is_live: np.ndarray, rows: Sequence[Sequence]
) -> None:
    """Write `rows` (`word_id, image_pks, tfs[, signatures[, geometry]]` blobs, all rows of
    one width) back as one merged row per word, without the postings of images that are
    not live."""
    if not rows:
        return
    word_all, pk_all, lengths = _flat_postings(rows)
    tf_all = decode_tfs([r[2] for r in rows], lengths)
    order = np.flatnonzero(_alive(pk_all, is_live))
    order = order[np.lexsort((pk_all[order], word_all[order]))]
    per_occurrence: list[np.ndarray | None] = [None, None]
    if len(rows[0]) > 3:
        starts = np.concatenate([[0], np.cumsum(tf_all, dtype=np.int64)])[order]
        counts = tf_all[order].astype(np.int64)
        # Occurrences of the kept postings, posting by posting in the new order.
        within = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        taken = np.repeat(starts, counts) + within
        for column, dtype in ((3, "<u8"), (4, "<u2")):
            if len(rows[0]) > column:
                values = np.frombuffer(b"".join(r[column] for r in rows), dtype)
                per_occurrence[column - 3] = values[taken]
    signatures = None if per_occurrence[0] is None else per_occurrence[0].astype(np.uint64)
    geometry = None if per_occurrence[1] is None else per_occurrence[1].astype(np.uint16)
    word_all, pk_all, tf_all = word_all[order], pk_all[order], tf_all[order]
    unique_words, starts = np.unique(word_all, return_index=True)
    offsets = np.append(starts, word_all.size)
    lists = PostingLists(unique_words, offsets, pk_all, tf_all, signatures, geometry)
    write_segment(conn, segment_id, lists)
