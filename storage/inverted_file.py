"""The inverted file: visual word → packed posting arrays, and document frequencies.

Each write batch becomes a *segment*: one row per word it contains, holding the images
(`int32`, ascending), term counts (`uint16`) and, when the vocabulary has a Hamming
embedding, each occurrence's 64-bit signature. A query reads all segments of its words
with one statement; `compact` merges segments and drops deleted images.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from sqlalchemy import Connection, delete, func, insert, select, update
from sqlalchemy.dialects import postgresql

from viewfinder.storage.database import insert_many, sqlite_connection
from viewfinder.storage.schema import postings, word_stats

#: Bound parameters per IN (...) list; well under every backend's limit.
_IN_CHUNK = 5000


def _chunks(values: Sequence[int], size: int = _IN_CHUNK) -> Iterable[list[int]]:
    for start in range(0, len(values), size):
        yield [int(v) for v in values[start:start + size]]


@dataclass(frozen=True)
class PostingLists:
    """Postings grouped by word, sorted by word then image: the postings of `words[i]`
    are `pks[offsets[i]:offsets[i+1]]` (`int32`) with term counts `tfs` (`uint16`).
    `signatures`, when present, is `(Σ tfs,) uint64`: each occurrence's Hamming signature,
    posting by posting."""

    words: np.ndarray
    offsets: np.ndarray
    pks: np.ndarray
    tfs: np.ndarray
    signatures: np.ndarray | None = None

    def occurrence_offsets(self) -> np.ndarray:
        """`(P+1,) int64`: the signatures of posting `j` are `signatures[o[j]:o[j+1]]`."""
        return np.concatenate([[0], np.cumsum(self.tfs, dtype=np.int64)])


@dataclass(frozen=True)
class Postings:
    """The postings of a query's words as flat `(P,)` arrays: `word_index` (into the
    query's words, `int32`), `image_pks` (`int32`), `tfs` (`uint16`); `signatures`
    `(Σ tfs,) uint64` posting by posting, or None when any posting read has none."""

    word_index: np.ndarray
    image_pks: np.ndarray
    tfs: np.ndarray
    signatures: np.ndarray | None = None

    @classmethod
    def empty(cls) -> Postings:
        return cls(np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0, np.uint16),
                   np.zeros(0, np.uint64))


def group_postings(image_pks: np.ndarray, words: np.ndarray, signatures: np.ndarray | None = None
                   ) -> PostingLists:
    """Group per-keypoint `(image_pk, word)` pairs (`(N,)` int arrays, with their `(N,)
    uint64` signatures when given) into postings sorted by word then image."""
    key = words.astype(np.int64) << 32 | image_pks.astype(np.int64)
    order = np.argsort(key, kind="stable")
    pairs, counts = np.unique(key[order], return_counts=True)
    pair_words = (pairs >> 32).astype(np.int64)
    pks = (pairs & 0xFFFFFFFF).astype(np.int32)
    unique_words, starts = np.unique(pair_words, return_index=True)
    offsets = np.append(starts, pair_words.size).astype(np.int64)
    if counts.size and counts.max() > 65535:  # a term count beyond uint16 is clipped
        counts, signatures = np.minimum(counts, 65535), None
    sorted_signatures = None if signatures is None else np.asarray(signatures, np.uint64)[order]
    return PostingLists(unique_words, offsets, pks, counts.astype(np.uint16), sorted_signatures)


def write_segment(conn: Connection, segment_id: int, lists: PostingLists) -> None:
    """Insert one segment (the output of `group_postings`)."""
    pk_bytes, tf_bytes = lists.pks.astype("<i4").tobytes(), lists.tfs.astype("<u2").tobytes()
    offsets = lists.offsets
    if lists.signatures is None:
        rows = [(int(w), segment_id, pk_bytes[4 * offsets[i]:4 * offsets[i + 1]],
                 tf_bytes[2 * offsets[i]:2 * offsets[i + 1]], None) for i, w in enumerate(lists.words)]
    else:
        occ = lists.occurrence_offsets()[offsets]
        sig_bytes = lists.signatures.astype("<u8").tobytes()
        rows = [(int(w), segment_id, pk_bytes[4 * offsets[i]:4 * offsets[i + 1]],
                 tf_bytes[2 * offsets[i]:2 * offsets[i + 1]], sig_bytes[8 * occ[i]:8 * occ[i + 1]])
                for i, w in enumerate(lists.words)]
    insert_many(conn, postings, rows)


def read_postings(conn: Connection, words: np.ndarray) -> Postings:
    """Postings of `words` (distinct ids); `word_index` refers to positions in `words`."""
    position = {int(w): i for i, w in enumerate(words)}
    idx_parts: list[np.ndarray] = []
    pk_parts: list[np.ndarray] = []
    tf_parts: list[np.ndarray] = []
    sig_parts: list[bytes] = []
    complete = True  # every row read carries signatures
    raw = sqlite_connection(conn)
    for chunk in _chunks(words):
        if raw is not None:
            # The DB-API cursor avoids SQLAlchemy's per-row overhead on the hot path.
            marks = ",".join("?" * len(chunk))
            rows = raw.execute(
                f"SELECT word_id, image_pks, tfs, signatures FROM postings WHERE word_id IN ({marks})", chunk)
        else:
            rows = conn.execute(select(postings.c.word_id, postings.c.image_pks, postings.c.tfs,
                                       postings.c.signatures).where(postings.c.word_id.in_(chunk)))
        for word_id, pk_blob, tf_blob, sig_blob in rows:
            pk = np.frombuffer(pk_blob, np.int32)
            pk_parts.append(pk)
            tf_parts.append(np.frombuffer(tf_blob, np.uint16))
            idx_parts.append(np.full(pk.size, position[word_id], np.int32))
            if sig_blob is None:
                complete = False
            elif complete:
                sig_parts.append(sig_blob)
    if not pk_parts:
        return Postings.empty()
    signatures = np.frombuffer(b"".join(sig_parts), "<u8").astype(np.uint64) if complete else None
    return Postings(np.concatenate(idx_parts), np.concatenate(pk_parts), np.concatenate(tf_parts), signatures)


def document_frequencies(conn: Connection, words: np.ndarray) -> np.ndarray:
    """df of `words` as `(W,) int64`, in the same order (0 for unknown words)."""
    out = np.zeros(len(words), np.int64)
    position = {int(w): i for i, w in enumerate(words)}
    raw = sqlite_connection(conn)
    for chunk in _chunks(words):
        if raw is not None:
            rows = raw.execute(f"SELECT word_id, df FROM word_stats WHERE word_id IN "
                               f"({','.join('?' * len(chunk))})", chunk)
        else:
            rows = conn.execute(select(word_stats.c.word_id, word_stats.c.df)
                                .where(word_stats.c.word_id.in_(chunk)))
        for w, df in rows:
            out[position[w]] = df
    return out


def all_document_frequencies(conn: Connection, num_words: int) -> np.ndarray:
    """df of every word `0 … num_words-1` as a dense `(num_words,) int64` array."""
    dense = np.zeros(num_words, np.int64)
    rows = conn.execute(select(word_stats.c.word_id, word_stats.c.df)).all()
    if rows:
        flat = np.fromiter((v for r in rows for v in r), np.int64, count=2 * len(rows)).reshape(-1, 2)
        dense[flat[:, 0]] = flat[:, 1]
    return dense


def add_document_frequencies(conn: Connection, words: np.ndarray, deltas: np.ndarray) -> None:
    """Add `deltas` to the df of `words` (distinct ids), creating missing rows."""
    rows = [(int(w), int(d)) for w, d in zip(words, deltas) if d]
    if not rows:
        return
    raw = sqlite_connection(conn)
    if raw is not None:
        raw.executemany("INSERT INTO word_stats (word_id, df) VALUES (?, ?) "
                        "ON CONFLICT (word_id) DO UPDATE SET df = df + excluded.df", rows)
        return
    if conn.dialect.name == "postgresql":
        for start in range(0, len(rows), 50_000):
            stmt = postgresql.insert(word_stats)
            stmt = stmt.on_conflict_do_update(index_elements=[word_stats.c.word_id],
                                              set_={"df": word_stats.c.df + stmt.excluded.df})
            conn.execute(stmt, [{"word_id": w, "df": d} for w, d in rows[start:start + 50_000]])
        return
    existing = set()
    for chunk in _chunks([w for w, _ in rows]):
        existing |= set(conn.execute(select(word_stats.c.word_id)
                                     .where(word_stats.c.word_id.in_(chunk))).scalars())
    for w, d in rows:
        if w in existing:
            conn.execute(update(word_stats).where(word_stats.c.word_id == w).values(df=word_stats.c.df + d))
        else:
            conn.execute(insert(word_stats).values(word_id=w, df=d))


def num_segments(conn: Connection) -> int:
    return int(conn.execute(select(func.count(func.distinct(postings.c.segment_id)))).scalar_one())


def compact(conn: Connection, live_pks: np.ndarray, segment_id: int = 0,
            words_per_pass: int = 200_000) -> None:
    """Merge every word's segments into one row and drop postings of images not in
    `live_pks` (`(n,) int` ascending). Processes the vocabulary in word-id ranges to bound
    memory. Signatures are kept for a word only when every segment of it has them."""
    max_word = conn.execute(select(func.max(postings.c.word_id))).scalar()
    if max_word is None:
        return
    is_live = np.zeros(int(max(live_pks.max(initial=0), 0)) + 1, bool)
    is_live[live_pks] = True
    for lo in range(0, int(max_word) + 1, words_per_pass):
        hi = lo + words_per_pass
        raw = sqlite_connection(conn)
        if raw is not None:
            rows = raw.execute("SELECT word_id, image_pks, tfs, signatures FROM postings "
                               "WHERE word_id >= ? AND word_id < ?", (lo, hi)).fetchall()
        else:
            rows = conn.execute(select(postings.c.word_id, postings.c.image_pks, postings.c.tfs,
                                       postings.c.signatures)
                                .where(postings.c.word_id >= lo, postings.c.word_id < hi)).all()
        if not rows:
            continue
        conn.execute(delete(postings).where(postings.c.word_id >= lo, postings.c.word_id < hi))
        signed = [r for r in rows if r[3] is not None]
        unsigned_words = {r[0] for r in rows if r[3] is None}
        # A word with any unsigned segment loses its signatures (they would not cover it).
        _rewrite(conn, segment_id, is_live, [r[:3] for r in rows if r[0] in unsigned_words], signed=False)
        _rewrite(conn, segment_id, is_live, [r for r in signed if r[0] not in unsigned_words], signed=True)


def _rewrite(conn: Connection, segment_id: int, is_live: np.ndarray, rows: Sequence[Sequence],
             signed: bool) -> None:
    """Write `rows` (`word_id, image_pks, tfs[, signatures]` blobs) back as one merged
    row per word, without the postings of images that are not live."""
    if not rows:
        return
    lengths = np.fromiter((len(r[1]) // 4 for r in rows), np.int64, count=len(rows))
    word_all = np.repeat(np.fromiter((r[0] for r in rows), np.int64, count=len(rows)), lengths)
    pk_all = np.frombuffer(b"".join(r[1] for r in rows), np.int32)
    tf_all = np.frombuffer(b"".join(r[2] for r in rows), np.uint16)
    keep = np.zeros(pk_all.size, bool)
    known = pk_all < is_live.size  # larger pks belong to deleted images
    keep[known] = is_live[pk_all[known]]
    order = np.flatnonzero(keep)
    order = order[np.lexsort((pk_all[order], word_all[order]))]
    signatures = None
    if signed:
        sig_all = np.frombuffer(b"".join(r[3] for r in rows), "<u8")
        starts = np.concatenate([[0], np.cumsum(tf_all, dtype=np.int64)])[order]
        counts = tf_all[order].astype(np.int64)
        # Occurrences of the kept postings, posting by posting in the new order.
        within = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        signatures = sig_all[np.repeat(starts, counts) + within].astype(np.uint64)
    word_all, pk_all, tf_all = word_all[order], pk_all[order], tf_all[order]
    unique_words, starts = np.unique(word_all, return_index=True)
    offsets = np.append(starts, word_all.size)
    write_segment(conn, segment_id, PostingLists(unique_words, offsets, pk_all, tf_all, signatures))
