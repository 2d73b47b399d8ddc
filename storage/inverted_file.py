"""The inverted file: visual word → packed posting arrays, and document frequencies.

Each write batch becomes a *segment*: one row per word it contains, holding the images
(`int32`, ascending) and term counts (`uint16`). A query reads all segments of its words
with one statement; `compact` merges segments and drops deleted images.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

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


def group_postings(image_pks: np.ndarray, words: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Group per-keypoint `(image_pk, word)` pairs into postings sorted by word then image.

    Inputs are `(N,)` int arrays. Returns `(unique_words (W,), offsets (W+1,), pks (P,)
    int32, tfs (P,) uint16)`: postings of `unique_words[i]` are `pks[offsets[i]:offsets[i+1]]`.
    """
    key = words.astype(np.int64) << 32 | image_pks.astype(np.int64)
    pairs, counts = np.unique(key, return_counts=True)
    pair_words = (pairs >> 32).astype(np.int64)
    pks = (pairs & 0xFFFFFFFF).astype(np.int32)
    unique_words, starts = np.unique(pair_words, return_index=True)
    offsets = np.append(starts, pair_words.size).astype(np.int64)
    return unique_words, offsets, pks, np.minimum(counts, 65535).astype(np.uint16)


def write_segment(conn: Connection, segment_id: int, unique_words: np.ndarray,
                  offsets: np.ndarray, pks: np.ndarray, tfs: np.ndarray) -> None:
    """Insert one segment (the output of `group_postings`)."""
    pk_bytes, tf_bytes = pks.astype("<i4").tobytes(), tfs.astype("<u2").tobytes()
    rows = [(int(w), segment_id, pk_bytes[4 * offsets[i]:4 * offsets[i + 1]],
             tf_bytes[2 * offsets[i]:2 * offsets[i + 1]]) for i, w in enumerate(unique_words)]
    insert_many(conn, postings, rows)


def read_postings(conn: Connection, words: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Postings of `words` (distinct ids): `(word_index (P,) int32, image_pks (P,) int32,
    tfs (P,) uint16)` where `word_index` refers to positions in `words`."""
    position = {int(w): i for i, w in enumerate(words)}
    idx_parts: list[np.ndarray] = []
    pk_parts: list[np.ndarray] = []
    tf_parts: list[np.ndarray] = []
    raw = sqlite_connection(conn)
    for chunk in _chunks(words):
        if raw is not None:
            # The DB-API cursor avoids SQLAlchemy's per-row overhead on the hot path.
            marks = ",".join("?" * len(chunk))
            rows = raw.execute(
                f"SELECT word_id, image_pks, tfs FROM postings WHERE word_id IN ({marks})", chunk)
        else:
            rows = conn.execute(select(postings.c.word_id, postings.c.image_pks, postings.c.tfs)
                                .where(postings.c.word_id.in_(chunk)))
        for word_id, pk_blob, tf_blob in rows:
            pk = np.frombuffer(pk_blob, np.int32)
            pk_parts.append(pk)
            tf_parts.append(np.frombuffer(tf_blob, np.uint16))
            idx_parts.append(np.full(pk.size, position[word_id], np.int32))
    if not pk_parts:
        return np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0, np.uint16)
    return np.concatenate(idx_parts), np.concatenate(pk_parts), np.concatenate(tf_parts)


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
    memory."""
    max_word = conn.execute(select(func.max(postings.c.word_id))).scalar()
    if max_word is None:
        return
    is_live = np.zeros(int(max(live_pks.max(initial=0), 0)) + 1, bool)
    is_live[live_pks] = True
    for lo in range(0, int(max_word) + 1, words_per_pass):
        hi = lo + words_per_pass
        raw = sqlite_connection(conn)
        if raw is not None:
            rows = raw.execute("SELECT word_id, image_pks, tfs FROM postings "
                               "WHERE word_id >= ? AND word_id < ?", (lo, hi)).fetchall()
        else:
            rows = conn.execute(select(postings.c.word_id, postings.c.image_pks, postings.c.tfs)
                                .where(postings.c.word_id >= lo, postings.c.word_id < hi)).all()
        if not rows:
            continue
        lengths = np.fromiter((len(r[1]) // 4 for r in rows), np.int64, count=len(rows))
        word_all = np.repeat(np.fromiter((r[0] for r in rows), np.int64, count=len(rows)), lengths)
        pk_all = np.frombuffer(b"".join(r[1] for r in rows), np.int32)
        tf_all = np.frombuffer(b"".join(r[2] for r in rows), np.uint16)
        keep = np.zeros(pk_all.size, bool)
        known = pk_all < is_live.size  # larger pks belong to deleted images
        keep[known] = is_live[pk_all[known]]
        word_all, pk_all, tf_all = word_all[keep], pk_all[keep], tf_all[keep]
        order = np.lexsort((pk_all, word_all))
        word_all, pk_all, tf_all = word_all[order], pk_all[order], tf_all[order]
        unique_words, starts = np.unique(word_all, return_index=True)
        offsets = np.append(starts, word_all.size)
        conn.execute(delete(postings).where(postings.c.word_id >= lo, postings.c.word_id < hi))
        write_segment(conn, segment_id, unique_words, offsets, pk_all, tf_all)
