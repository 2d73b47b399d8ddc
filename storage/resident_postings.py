"""The inverted file held in memory, compactly: `ResidentPostings`, a snapshot of every
posting row of an index whose `read_postings` returns exactly the arrays of the SQL read
(`inverted_file.read_postings`) on the same state of the index.

Layout. The rows (one per word and segment) are kept in primary-key order, by word then
segment, in a few *parts* (the rows of a full load, then of segments written since), each
with a directory (each row's word, ascending, and its offsets into the postings, the
occurrences and the pk stream). A row's image pks are Elias–Fano coded (Elias 1974, Fano
1971; Vigna, "Quasi-succinct indices", WSDM 2013): of `n` pks below `u`, each pk's
`l = ⌊log2(u / n)⌋` low bits are packed, then its high part in unary, at most `2 + l`
bits a pk, byte-aligned row by row and decoded vectorised over all the rows of a query
(each pk on its own: no prefix sum). Term counts are `uint8`, 255 escaping to a side table
of `uint16` counts. Signatures (`uint64`) and angle and scale codes (`uint16`) are kept
one per occurrence; a row without them (written before they existed) holds zeros in their
place and a kind that makes a read covering it return None, as SQL does.

Catching up, as `load_snapshot` (`viewfinder.service.search.snapshot`) does: nothing to
do while the write generation stands; while the postings epoch stands
(`IndexReader.postings_epoch`), the rows of the segments written since (a segment's id is
the generation of the write that added it) make one more part, merged in memory into the
one before once that one is not larger; when it moved (a compaction rewrote the rows),
everything is read again. A new weighting or new hub factors rewrite no posting row and
cost no reload.
Deleted images keep their postings until a compaction, as in SQL. Every array is
read-only and an object is never modified: concurrent readers need no lock.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from viewfinder.storage.elias_fano import expand_ranges, gather_ranges, pack_pks, unpack_pks
from viewfinder.storage.index_reader import IndexReader
from viewfinder.storage.inverted_file import Postings, decode_tfs

#: A term count of this value or more is looked up in the escape table.
_TF_ESCAPE = 255
#: Row kinds: 0 without signatures, 1 with signatures only, 2 with both.
_BOTH = 2


@dataclass(frozen=True)
class ResidentOptions:
    """How `ResidentPostings` reads and keeps the postings."""

    words_per_pass: int = 50_000  # word ids read from SQL at a time, at most
    bytes_per_pass: int = 64 << 20  # about the bytes read (or merged) at a time: bounds memory
    merge_ratio: float = 1.0  # a part holding ≤ this times the newer one's postings absorbs it
    max_parts: int = 8  # parts kept at most (the two newest are merged past it)


_DEFAULT_OPTIONS = ResidentOptions()
#: What each array of a part codes, for `memory` (the others are the directory).
_MEMORY_GROUP = {"stream": "image_pks", "width": "image_pks", "tf8": "tfs", "escape_at": "tfs"}
_MEMORY_GROUP |= {"escape_tfs": "tfs", "signatures": "signatures", "geometry": "geometry"}


@dataclass(frozen=True, eq=False)
class _Rows:
    """Posting rows decoded, in primary-key order: `words` `(R,) int64` (ascending, a word's
    rows in segment order), `lengths` `(R,) int64` postings per row, `kinds` `(R,) uint8`;
    `pks` `(P,) int32`, `tfs` `(P,) uint16`; `signatures` `(Σ tfs,) uint64` and `geometry`
    `(Σ tfs,) uint16` (zeros for rows of a kind without them), None when no row has them."""

    words: np.ndarray
    lengths: np.ndarray
    kinds: np.ndarray
    pks: np.ndarray
    tfs: np.ndarray
    signatures: np.ndarray | None
    geometry: np.ndarray | None

    @classmethod
    def from_sql(cls, rows: Sequence[Sequence]) -> _Rows:
        """Rows `(word_id, image_pks, tfs, signatures, geometry)` as the database holds them."""
        lengths = np.fromiter((len(r[1]) >> 2 for r in rows), np.int64, count=len(rows))
        kinds = np.fromiter(
            (0 if r[3] is None else 1 if r[4] is None else _BOTH for r in rows),
            np.uint8,
            count=len(rows),
        )
        tfs = decode_tfs([r[2] for r in rows], lengths)
        occurrences = _row_sums(tfs, lengths).tolist()

        def column(i: int, kind: int, size: int, dtype: str) -> np.ndarray | None:
            if not (kinds >= kind).any():
                return None
            blobs = (
                r[i] if k >= kind else bytes(size * n)
                for r, k, n in zip(rows, kinds.tolist(), occurrences, strict=True)
            )
            return np.frombuffer(b"".join(blobs), dtype)

        return cls(
            np.fromiter((r[0] for r in rows), np.int64, count=len(rows)),
            lengths,
            kinds,
            np.frombuffer(b"".join(r[1] for r in rows), "<i4"),
            tfs,
            column(3, 1, 8, "<u8"),
            column(4, _BOTH, 2, "<u2"),
        )

    @classmethod
    def merged(cls, parts: Sequence[_Rows]) -> _Rows:
        """The rows of `parts`, each in primary-key order and of segments older than the
        next's, as one in primary-key order."""
        parts = [p for p in parts if p.words.size]
        if len(parts) <= 1:
            return parts[0] if parts else cls.from_sql([])

        occurrences = [int(p.tfs.sum(dtype=np.int64)) for p in parts]
        words, lengths = (
            np.concatenate([getattr(p, f) for p in parts]) for f in ("words", "lengths")
        )
        tfs = np.concatenate([p.tfs for p in parts])
        signatures = _joined([p.signatures for p in parts], occurrences, np.uint64)
        geometry = _joined([p.geometry for p in parts], occurrences, np.uint16)
        order = np.argsort(words, kind="stable")  # older rows first within a word
        posting = expand_ranges((np.cumsum(lengths) - lengths)[order], lengths[order])
        per_row = _row_sums(tfs, lengths)
        occurrence = expand_ranges((np.cumsum(per_row) - per_row)[order], per_row[order])
        return cls(
            words[order],
            lengths[order],
            np.concatenate([p.kinds for p in parts])[order],
            np.concatenate([p.pks for p in parts])[posting],
            tfs[posting],
            None if signatures is None else signatures[occurrence],
            None if geometry is None else geometry[occurrence],
        )


@dataclass(frozen=True, eq=False)
class _Part:
    """Rows of some segments, coded: per row (`R`), its word `row_words` `(R,) int32`
    (ascending: the directory), offsets `row_postings`, `row_occurrences` and `row_bytes`
    `(R+1,)` into the postings, the occurrences and the pk `stream` (`pack_pks`), `width`
    `(R,) uint8` and `kinds` `(R,) uint8`; per posting `tf8` `(P,) uint8`, the counts of
    255 and more in `escape_tfs` `uint16` at the posting indices `escape_at` (ascending);
    per occurrence `signatures` `uint64` and `geometry` `uint16` (or None)."""

    row_words: np.ndarray
    row_postings: np.ndarray
    row_occurrences: np.ndarray
    row_bytes: np.ndarray
    width: np.ndarray
    kinds: np.ndarray
    stream: np.ndarray
    tf8: np.ndarray
    escape_at: np.ndarray
    escape_tfs: np.ndarray
    signatures: np.ndarray | None
    geometry: np.ndarray | None

    def __post_init__(self) -> None:
        for value in vars(self).values():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)

    @property
    def num_postings(self) -> int:
        return int(self.row_postings[-1])

    def memory(self) -> dict[str, int]:
        """Bytes held, by what they code (see `ResidentPostings.memory`)."""
        sizes = dict.fromkeys(("image_pks", "tfs", "signatures", "geometry", "directory"), 0)
        for name, value in vars(self).items():
            if isinstance(value, np.ndarray):
                sizes[_MEMORY_GROUP.get(name, "directory")] += value.nbytes
        return sizes

    @classmethod
    def build(cls, chunks: Iterable[_Rows]) -> _Part:
        """The part of `chunks`: rows in primary-key order, each chunk's words past the
        previous chunk's."""
        coded = [_encode(c) for c in chunks if c.words.size] or [_encode(_Rows.from_sql([]))]

        def offsets(key: str) -> np.ndarray:
            return _chained([c[key] for c in coded])

        def concatenated(key: str, *tail: np.ndarray) -> np.ndarray:
            arrays = [c.pop(key) for c in coded] + list(tail)
            return _joined(arrays, [a.size for a in arrays], arrays[0].dtype)

        posting_bases = np.cumsum([0] + [int(c["row_postings"][-1]) for c in coded[:-1]])
        occurrences = [int(c["row_occurrences"][-1]) for c in coded]
        return cls(
            row_words=concatenated("row_words"),
            row_postings=offsets("row_postings"),
            row_occurrences=offsets("row_occurrences"),
            row_bytes=offsets("row_bytes"),
            width=concatenated("width"),
            kinds=concatenated("kinds"),
            stream=concatenated("stream", np.zeros(4, np.uint8)),
            tf8=concatenated("tf8"),
            escape_at=np.concatenate(
                [c["escape_at"] + int(b) for c, b in zip(coded, posting_bases, strict=True)]
            ),
            escape_tfs=concatenated("escape_tfs"),
            signatures=_joined([c.pop("signatures") for c in coded], occurrences, np.uint64),
            geometry=_joined([c.pop("geometry") for c in coded], occurrences, np.uint16),
        )

    def rows_of(self, words: np.ndarray) -> np.ndarray:
        """`(R',) int64`: the rows of `words` (`(Q,) int64`, ascending, distinct), in order."""
        # Searched as `int32`, as stored (numpy would convert the whole directory).
        words = words[(words >= 0) & (words < 2**31)].astype(np.int32)
        first = np.searchsorted(self.row_words, words)
        return expand_ranges(first, np.searchsorted(self.row_words, words, "right") - first)

    def decode(self, rows: np.ndarray) -> _Rows:
        """The rows `rows` (`(R',) int64`, ascending), decoded."""
        p0 = self.row_postings[rows].astype(np.int64)
        lengths = self.row_postings[rows + 1].astype(np.int64) - p0
        tfs = gather_ranges(self.tf8, p0, lengths).astype(np.uint16)
        escaped = np.flatnonzero(tfs >= _TF_ESCAPE)
        if escaped.size:  # their postings: the row each falls in, and its place there
            out_start = np.cumsum(lengths) - lengths
            row = np.searchsorted(out_start, escaped, "right") - 1
            posting = p0[row] + escaped - out_start[row]
            tfs[escaped] = self.escape_tfs[np.searchsorted(self.escape_at, posting)]
        pks = unpack_pks(
            self.stream, self.width[rows], self.row_bytes[rows], self.row_bytes[rows + 1], lengths
        )
        o0 = self.row_occurrences[rows].astype(np.int64)
        occurrences = self.row_occurrences[rows + 1].astype(np.int64) - o0
        return _Rows(
            self.row_words[rows].astype(np.int64),
            lengths,
            self.kinds[rows],
            pks,
            tfs,
            None if self.signatures is None else gather_ranges(self.signatures, o0, occurrences),
            None if self.geometry is None else gather_ranges(self.geometry, o0, occurrences),
        )

    def rows_between(self, lo: int, hi: int) -> np.ndarray:
        """`(R',) int64`: the rows of the words `lo ≤ word < hi`."""
        first, last = np.searchsorted(self.row_words, [lo, hi])
        return np.arange(first, last, dtype=np.int64)

    def postings_below(self, words: np.ndarray) -> np.ndarray:
        """`(Q,) int64`: the postings of this part's words below each of `words`."""
        return self.row_postings[np.searchsorted(self.row_words, words)].astype(np.int64)


@dataclass(frozen=True, eq=False)
class ResidentPostings:
    """Every posting of an index at write `generation` (and postings `epoch`), in memory, in
    `parts` (of ever newer segments).

    `read_postings(words)` returns the arrays `inverted_file.read_postings` returns on the
    same state of the index, equal in values, dtypes and order. Build with `load`, follow
    the index with `refreshed`.
    """

    generation: int
    epoch: int
    parts: tuple[_Part, ...]
    options: ResidentOptions = _DEFAULT_OPTIONS

    @classmethod
    def load(cls, reader: IndexReader, options: ResidentOptions | None = None) -> ResidentPostings:
        """Every posting row as `reader` (one read transaction) sees them, read once, in
        ranges of `options.words_per_pass` word ids."""
        options = options or _DEFAULT_OPTIONS
        part = _read_part(reader, options, None)
        return cls(reader.generation(), reader.postings_epoch(), (part,), options)

    def refreshed(self, reader: IndexReader) -> ResidentPostings:
        """The postings as `reader` (one read transaction) sees them: this object when the
        generation is the same; when the postings epoch is and the generation is newer, a
        copy that shares the parts held and reads the rows of the segments after `generation`
        alone; else (a compaction, a reader older than this object) a full load."""
        generation, epoch = reader.generation(), reader.postings_epoch()
        if generation == self.generation:
            return self
        if epoch != self.epoch or generation < self.generation:
            return self.load(reader, self.options)
        new = _read_part(reader, self.options, self.generation)
        parts = self.parts if new.num_postings == 0 else self.parts + (new,)
        return ResidentPostings(generation, epoch, _settled(parts, self.options), self.options)

    def read_postings(self, words: np.ndarray) -> Postings:
        """Postings of `words` (`(Q,)` int ids, distinct): see `inverted_file.read_postings`.

        Rows come by ascending word id, a word's rows by ascending segment, a row's
        postings by ascending image pk; `word_index` `(P,) int32` refers to positions in
        `words`, `image_pks` `(P,) int32`, `tfs` `(P,) uint16`; `signatures` `(Σ tfs,)
        uint64` or None when a row read has none, `geometry` `(Σ tfs,) uint16` or None
        when a row read has none or no signatures."""
        query = np.asarray(words).astype(np.int64, copy=False).ravel()
        # Sorted distinct ids; a repeated id refers to its last position, as in SQL.
        unique, last = np.unique(query[::-1], return_index=True)
        position = (query.size - 1 - last).astype(np.int32)
        rows = _Rows.merged([p.decode(p.rows_of(unique)) for p in self.parts])
        if not rows.words.size:
            return Postings.empty()
        word_index = np.repeat(position[np.searchsorted(unique, rows.words)], rows.lengths)
        signatures = geometry = None
        if (rows.kinds >= 1).all():
            signatures = rows.signatures
            if (rows.kinds == _BOTH).all():
                geometry = rows.geometry
        return Postings(word_index, rows.pks, rows.tfs, signatures, geometry)

    @property
    def num_postings(self) -> int:
        return sum(p.num_postings for p in self.parts)

    @property
    def nbytes(self) -> int:  # bytes of memory the arrays hold
        return sum(self.memory().values())

    @property
    def bytes_per_posting(self) -> float:
        return self.nbytes / self.num_postings if self.num_postings else 0.0

    def memory(self) -> dict[str, int]:
        """`nbytes` by what the bytes code: `image_pks`, `tfs`, `signatures`, `geometry` and
        `directory` (row words, offsets and kinds)."""
        sizes = [p.memory() for p in self.parts]
        return {key: sum(s[key] for s in sizes) for key in sizes[0]}


def _read_part(reader: IndexReader, options: ResidentOptions, after: int | None) -> _Part:
    """The part of the rows of the segments after `after` (of every segment when None)."""
    return _Part.build(
        _Rows.from_sql(rows)
        for rows in reader.iter_posting_rows(
            options.words_per_pass, after_segment=after, bytes_per_pass=options.bytes_per_pass
        )
    )


def _settled(parts: tuple[_Part, ...], options: ResidentOptions) -> tuple[_Part, ...]:
    """`parts` with the newest merged into the one before while that one holds at most
    `merge_ratio` times its postings, or while there are more than `max_parts`."""
    out = list(parts)
    while len(out) > 1 and (
        len(out) > options.max_parts
        or out[-2].num_postings <= options.merge_ratio * out[-1].num_postings
    ):
        out[-2:] = [_merged_parts(out[-2], out[-1], max(options.bytes_per_pass >> 4, 1))]
    return tuple(out)


def _merged_parts(older: _Part, newer: _Part, postings_per_pass: int) -> _Part:
    """One part of the rows of `older` then `newer` (of newer segments), merged in memory
    in ranges of consecutive words of about `postings_per_pass` postings."""
    words = np.union1d(older.row_words, newer.row_words).astype(np.int64)
    below = older.postings_below(words) + newer.postings_below(words)
    targets = np.arange(
        postings_per_pass, older.num_postings + newer.num_postings, postings_per_pass
    )
    starts = np.unique(np.r_[0, np.searchsorted(below, targets, "right") - 1])
    bounds = np.r_[words[starts], words[-1:] + 1].tolist() if words.size else []
    return _Part.build(
        _Rows.merged([p.decode(p.rows_between(lo, hi)) for p in (older, newer)])
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)
    )


def _encode(rows: _Rows) -> dict[str, np.ndarray | None]:
    """The coded arrays of `rows` (one chunk of a part), offsets from 0."""
    lengths = rows.lengths
    width, row_bytes, stream = pack_pks(rows.pks, lengths)
    escape_at = np.flatnonzero(rows.tfs >= _TF_ESCAPE)
    return {
        "row_words": rows.words.astype(np.int32),
        "row_postings": np.r_[0, np.cumsum(lengths)].astype(np.int64),
        "row_occurrences": np.r_[0, np.cumsum(_row_sums(rows.tfs, lengths))].astype(np.int64),
        "row_bytes": row_bytes,
        "width": width,
        "kinds": rows.kinds.astype(np.uint8),
        "stream": stream[:-4],
        "tf8": np.minimum(rows.tfs, _TF_ESCAPE).astype(np.uint8),
        "escape_at": escape_at.astype(np.int64),
        "escape_tfs": rows.tfs[escape_at].astype(np.uint16),
        "signatures": rows.signatures,
        "geometry": rows.geometry,
    }


def _row_sums(tfs: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """`(R,) int64`: the sum of each row's term counts (its occurrences)."""
    sums = np.zeros(lengths.size, np.int64)
    full = lengths > 0
    if full.any():
        starts = (np.cumsum(lengths) - lengths)[full]
        sums[full] = np.add.reduceat(tfs.astype(np.int64), starts)
    return sums


def _joined(arrays: list, sizes: list[int], dtype: type) -> np.ndarray | None:
    """`arrays` end to end, each None as `sizes[i]` zeros of `dtype`; None when all are.
    Empties `arrays` as it copies them, so that the peak is the result and one of them."""
    if all(a is None for a in arrays):
        return None
    out, at = np.empty(sum(sizes), dtype), 0
    for i, n in enumerate(sizes):
        out[at : at + n], arrays[i] = 0 if arrays[i] is None else arrays[i], None
        at += n
    return out


def _chained(offsets: list[np.ndarray]) -> np.ndarray:
    """Offset arrays `(n_i + 1,)` from 0 as one `(Σ n_i + 1,)`, each shifted by the end of
    the one before: `uint32` when they fit, else `int64`."""
    ends = np.cumsum([0] + [int(o[-1]) for o in offsets])
    out = np.concatenate([ends[:1], *(o[1:] + e for o, e in zip(offsets, ends, strict=False))])
    return out.astype(np.uint32 if int(out[-1]) < 2**32 else np.int64)
