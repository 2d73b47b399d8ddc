"""The two rewrites of a whole index behind `viewfinder prepare`, each run by `IndexStore`
inside its own write transaction: freezing a new weighting (every live image renormalised
with it), and compaction (posting segments merged, deleted images purged, then the space
given back).
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import datetime, timezone

import numpy as np
from sqlalchemy import Connection, Engine, bindparam, delete, insert, select, update

from viewfinder.storage import inverted_file
from viewfinder.storage.index_reader import IndexReader, StoredWeighting, live_count
from viewfinder.storage.inverted_file import in_chunks
from viewfinder.storage.schema import descriptor_codes, images, keypoints, thumbnails, weighting

#: Images renormalised per UPDATE statement.
_NORMS_PER_STATEMENT = 50_000


def freeze_weighting(
    conn: Connection,
    generation: int,
    num_words: int,
    make_idf: Callable[[np.ndarray, int], np.ndarray] | tuple[np.ndarray, int],
    image_norms: Callable[[np.ndarray, np.ndarray], tuple[float, float]],
) -> StoredWeighting:
    """Store a new weighting, frozen at write `generation`, and renormalise every live image
    with it: the idf is `make_idf(df (num_words,) int64, num_images)`, each image's norms
    `image_norms(words (N,) int32, idf (num_words,) float32) → (l1, l2)`, given the document
    frequencies and words as of this transaction. `make_idf` may instead be a larger
    collection's `(idf (num_words,), num_images)`, counted over every shard of a sharded
    index this one is part of: it is then stored as it is."""
    reader = IndexReader(conn)
    if isinstance(make_idf, tuple):
        word_idf, num_images = np.asarray(make_idf[0], "<f4"), int(make_idf[1])
    else:
        num_images = live_count(conn)
        df = reader.all_document_frequencies(num_words)
        word_idf = np.asarray(make_idf(df, num_images), "<f4")
    rows = [
        {"b_pk": int(pk), "b_l1": l1, "b_l2": l2}
        for pk, words in reader.iter_image_words()
        for l1, l2 in [image_norms(words, word_idf)]
    ]
    stmt = (
        update(images)
        .where(images.c.pk == bindparam("b_pk"))
        .values(norm_l1=bindparam("b_l1"), norm_l2=bindparam("b_l2"))
    )
    for start in range(0, len(rows), _NORMS_PER_STATEMENT):
        conn.execute(stmt, rows[start : start + _NORMS_PER_STATEMENT])
    conn.execute(delete(weighting))
    conn.execute(
        insert(weighting).values(
            id=1,
            generation=generation,
            num_images=num_images,
            idf=word_idf.tobytes(),
            created_at=datetime.now(timezone.utc),
        )
    )
    return StoredWeighting(word_idf.astype(np.float32), num_images, generation)


def store_hub_factors(conn: Connection, factors: np.ndarray, generation: int) -> bool:
    """Keep `factors` `(n,) float32` by pk with the frozen weighting (the divisors of the
    images' ranking scores, `service.search.hubness`), in the write of `generation`; False
    when none is frozen yet. When the freeze was the write just before, the weighting
    records this one's generation: prepared as of it, nothing written since."""
    frozen = conn.execute(select(weighting.c.generation).where(weighting.c.id == 1)).scalar()
    if frozen is None:
        return False
    values: dict[str, object] = {"hub_factors": np.asarray(factors, "<f4").tobytes()}
    if frozen == generation - 1:
        values["generation"] = generation
    conn.execute(update(weighting).where(weighting.c.id == 1).values(**values))
    return True


def compact(conn: Connection) -> None:
    """Merge posting segments into one row per word and purge the deleted images: their
    postings, keypoints, codes, thumbnails and records."""
    live = np.array(
        conn.execute(select(images.c.pk).where(images.c.deleted.is_(False)).order_by(images.c.pk))
        .scalars()
        .all(),
        np.int64,
    )
    inverted_file.compact(conn, live)
    dead = conn.execute(select(images.c.pk).where(images.c.deleted.is_(True))).scalars().all()
    for chunk in in_chunks(dead):
        for table in (keypoints, descriptor_codes, thumbnails):
            conn.execute(delete(table).where(table.c.image_pk.in_(chunk)))
        conn.execute(delete(images).where(images.c.pk.in_(chunk)))


def return_free_space(engine: Engine) -> None:
    """Give the pages a compaction freed back to the file system (SQLite; on PostgreSQL,
    autovacuum reclaims dead tuples itself), outside any transaction."""
    if engine.dialect.name != "sqlite":
        return
    raw = engine.raw_connection()
    try:
        # `executescript` steps a statement to its end: the driver's `execute` would stop
        # `incremental_vacuum` after its first freed page.
        raw.driver_connection.executescript(
            "PRAGMA incremental_vacuum; PRAGMA wal_checkpoint(TRUNCATE);"
        )
    finally:
        raw.close()
