"""Database tables of an index (SQLAlchemy 2 Core metadata).

Postings are stored one row per (visual word, segment): each row holds all the images of
one write batch that contain the word, as packed arrays, so one read per query word
returns its postings. Segments are merged by compaction. A deleted image is flagged (with
the write generation that deleted it, so readers catch up on deletions incrementally);
compaction drops its postings and purges its rows.
"""

from __future__ import annotations

from sqlalchemy import (
    JSON,
    Boolean,
    Column,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Table,
    Text,
)

metadata = MetaData()

#: Key/value settings of the index: format version, write generation, weighting.
meta = Table(
    "meta",
    metadata,
    Column("key", String(64), primary_key=True),
    Column("value", Text, nullable=False),
)

images = Table(
    "images",
    metadata,
    Column("pk", Integer, primary_key=True, autoincrement=True),
    Column("image_id", String(1024), nullable=False, index=True),
    Column("source_path", Text, nullable=True),
    Column("width", Integer, nullable=False),
    Column("height", Integer, nullable=False),
    Column("num_features", Integer, nullable=False),
    Column("metadata", JSON, nullable=False, default=dict),
    Column("added_at", DateTime(timezone=True), nullable=False),
    # Write generation of the transaction that added the image.
    Column("added_generation", Integer, nullable=False, default=0, index=True),
    Column("deleted", Boolean, nullable=False, default=False, index=True),
    # Write generation of the transaction that deleted (or replaced) the image; NULL while live.
    Column("deleted_generation", Integer, nullable=True, index=True),
    Column("norm_l1", Float, nullable=False, default=0.0),
    Column("norm_l2", Float, nullable=False, default=0.0),
    sqlite_autoincrement=True,  # a purged image's pk is never given to a new one
)

#: Per-image keypoint geometry and visual words (packed `KEYPOINT_DTYPE` records).
keypoints = Table(
    "keypoints",
    metadata,
    Column("image_pk", Integer, ForeignKey("images.pk", ondelete="CASCADE"), primary_key=True),
    Column("data", LargeBinary, nullable=False),
)

#: Per-image descriptor codes: `(N, dims) int8` bytes, row-major, rows in keypoint order; `dims` is
#: the bytes per feature (the code's width: components, or components / 2 for 4-bit codes).
descriptor_codes = Table(
    "descriptor_codes",
    metadata,
    Column("image_pk", Integer, ForeignKey("images.pk", ondelete="CASCADE"), primary_key=True),
    Column("dims", Integer, nullable=False),
    Column("data", LargeBinary, nullable=False),
)

#: Small JPEG preview per image.
thumbnails = Table(
    "thumbnails",
    metadata,
    Column("image_pk", Integer, ForeignKey("images.pk", ondelete="CASCADE"), primary_key=True),
    Column("jpeg", LargeBinary, nullable=False),
)

vocabulary = Table(
    "vocabulary",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=True),
    Column("format_version", Integer, nullable=False),
    Column("num_words", Integer, nullable=False),
    Column("params", JSON, nullable=False),
    Column("data", LargeBinary, nullable=False),
    Column("created_at", DateTime(timezone=True), nullable=False),
)

#: The weighting frozen by the last `prepare`: `idf` is `(num_words,) float32` (0 for stop
#: words), used for every image's norms and every query until the next `prepare`.
weighting = Table(
    "weighting",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=False),  # always 1: one row
    Column("generation", Integer, nullable=False),  # write generation that froze it
    Column("num_images", Integer, nullable=False),  # live images it was computed over
    Column("idf", LargeBinary, nullable=False),
    Column("created_at", DateTime(timezone=True), nullable=False),
    # `(n,) float32` by image pk: the divisor of each image's ranking score for its hubness
    # (`service.search.hubness`), measured after the weighting was frozen; NULL until then.
    Column("hub_factors", LargeBinary, nullable=True),
)

#: Inverted file: `image_pks` is `(n,) int32` sorted, `tfs` the n term counts (`uint8`, or
#: `uint16` when one is past 255: `inverted_file.encode_tfs`);
#: `signatures`, when the vocabulary has a Hamming embedding, is `(Σ tfs,) uint64`: the
#: signature of each occurrence, image by image in `image_pks` order.
postings = Table(
    "postings",
    metadata,
    Column("word_id", Integer, primary_key=True, autoincrement=False),
    Column("segment_id", Integer, primary_key=True, autoincrement=False),
    Column("image_pks", LargeBinary, nullable=False),
    Column("tfs", LargeBinary, nullable=False),
    Column("signatures", LargeBinary, nullable=True),
    # Each occurrence's angle and scale code, `uint16`, in the order of the signatures
    # (schema 6; null in rows written before).
    Column("geometry", LargeBinary, nullable=True),
)
