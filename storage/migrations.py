"""Schema upgrades: an index written with an older table layout is rewritten in place, one
version at a time, when it is opened for writing (`IndexStore(…, upgrade=True)` or
`create=True`), inside the one write transaction that also records the new version.

The versions, each upgraded from the one before:

- 3: `postings.signatures` (the Hamming embedding), quantised 10-byte keypoint records;
- 4: no `word_stats` table (document frequencies are counted from the postings at `prepare`);
- 5: one-byte term counts in the postings (`inverted_file.encode_tfs`), 9-byte keypoint
  records;
- 6: `postings.geometry`, each occurrence's angle and scale code for weak geometric
  consistency (rows written before have none: a query reading them ranks without it until
  the images are indexed again).
- 7: `weighting.hub_factors`, the damping of each image's ranking score for its hubness
  (NULL until the next `prepare` measures it).
"""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy import Connection, LargeBinary, bindparam, select, update

from viewfinder.storage import inverted_file
from viewfinder.storage.keypoint_store import repack_version_2, repack_version_4
from viewfinder.storage.schema import keypoints

#: Version of the table layout this program writes; an older index is upgraded (see
#: `is_upgradable`), any other version is refused.
SCHEMA_VERSION = 7


def is_upgradable(version: int) -> bool:
    """Whether an index of schema `version` can be upgraded to `SCHEMA_VERSION`."""
    return version in _UPGRADES


def upgrade_schema(conn: Connection, version: int) -> None:
    """Upgrade the tables of an index of schema `version` (≤ `SCHEMA_VERSION`) to
    `SCHEMA_VERSION`, step by step, in the caller's write transaction; recording the new
    version is the caller's."""
    for step in range(version, SCHEMA_VERSION):
        _UPGRADES[step](conn)


def _upgrade_2_to_3(conn: Connection, batch: int = 2000) -> None:
    """Schema 2 → 3: postings gain a nullable `signatures` column (old rows have none) and
    keypoint blobs are repacked in the quantised 10-byte layout."""
    blob = LargeBinary().compile(dialect=conn.dialect)
    conn.exec_driver_sql(f"ALTER TABLE postings ADD COLUMN signatures {blob}")
    _rewrite_keypoints(conn, repack_version_2, batch)


def _upgrade_3_to_4(conn: Connection) -> None:
    """Schema 3 → 4: the `word_stats` table of document frequencies kept up to date by every
    write is dropped; `prepare` counts them from the postings."""
    conn.exec_driver_sql("DROP TABLE IF EXISTS word_stats")


def _upgrade_4_to_5(conn: Connection, batch: int = 2000, words_per_pass: int = 20_000) -> None:
    """Schema 4 → 5: keypoint records lose a byte (24-bit words) and the term counts of the
    postings, `uint16` in schema 4, take one byte where they fit (`inverted_file.encode_tfs`)."""
    _rewrite_keypoints(conn, repack_version_4, batch)
    inverted_file.recode_two_byte_tfs(conn, words_per_pass)


def _upgrade_5_to_6(conn: Connection) -> None:
    """Schema 5 → 6: postings gain a nullable `geometry` column (old rows have none)."""
    blob = LargeBinary().compile(dialect=conn.dialect)
    conn.exec_driver_sql(f"ALTER TABLE postings ADD COLUMN geometry {blob}")


def _upgrade_6_to_7(conn: Connection) -> None:
    """Schema 6 → 7: the weighting gains a nullable `hub_factors` column."""
    blob = LargeBinary().compile(dialect=conn.dialect)
    conn.exec_driver_sql(f"ALTER TABLE weighting ADD COLUMN hub_factors {blob}")


def _rewrite_keypoints(conn: Connection, repack: Callable[[bytes], bytes], batch: int) -> None:
    """Replace every keypoint blob by `repack(blob)`, `batch` images at a time."""
    last = -1
    while True:
        rows = conn.execute(
            select(keypoints.c.image_pk, keypoints.c.data)
            .where(keypoints.c.image_pk > last)
            .order_by(keypoints.c.image_pk)
            .limit(batch)
        ).all()
        if not rows:
            return
        conn.execute(
            update(keypoints).where(keypoints.c.image_pk == bindparam("pk")),
            [{"pk": pk, "data": repack(data)} for pk, data in rows],
        )
        last = rows[-1][0]


#: Upgrade from schema version `v` to `v + 1`, run inside one write transaction.
_UPGRADES: dict[int, Callable[[Connection], None]] = {
    2: _upgrade_2_to_3,
    3: _upgrade_3_to_4,
    4: _upgrade_4_to_5,
    5: _upgrade_5_to_6,
    6: _upgrade_6_to_7,
}
