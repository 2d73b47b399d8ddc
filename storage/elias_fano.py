"""Elias–Fano coding of posting rows (Elias 1974, Fano 1971; Vigna, "Quasi-succinct
indices", WSDM 2013), as `resident_postings` keeps an inverted file in memory, and the
gathers of row ranges its reads make.

`pack_pks` codes rows of ascending pks; `unpack_pks` decodes any subset of the rows. Both
decoding and `gather_ranges` run as compiled loops (numba) when numba is importable and
`VIEWFINDER_KERNEL` is not `numpy`, and as numpy otherwise: the same arrays either way.
Pure: arrays in, arrays out.
"""

from __future__ import annotations

import os

import numpy as np

try:
    from numba import njit
except ImportError:  # the numpy paths below serve
    njit = None

#: The environment variable that forces the numpy paths (`numpy`), here and in the
#: compiled Hamming pass.
KERNEL_VARIABLE = "VIEWFINDER_KERNEL"
#: Low bits of a pk at most, so that they and their shift fit a 4-byte window; a row of
#: fewer than one pk in 2^25 (an index of more images than that) pays it in high bits.
MAX_LOW_BITS = 24


def compiled() -> bool:
    """Whether numba is importable and `VIEWFINDER_KERNEL` does not ask for numpy."""
    return njit is not None and os.environ.get(KERNEL_VARIABLE, "").lower() != "numpy"


def pack_pks(pks: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Elias–Fano code of rows of pks: `pks` `(P,) int` (≥ 0, ascending within a row),
    rows of `lengths` `(R,) int` pks. Returns each row's low-bit width `(R,) uint8`, its
    byte offsets `(R+1,) int64` into the stream and the stream `(B + 4,) uint8` (4 zero
    bytes at the end, so that every 4-byte window of a row is inside). A row is its pks'
    low bits, least significant first, then from the next byte the bit
    `(pk >> width) + i` of its `i`-th pk set."""
    pks, lengths = np.asarray(pks, np.int64), np.asarray(lengths, np.int64)
    starts = np.cumsum(lengths) - lengths
    within = np.arange(pks.size) - np.repeat(starts, lengths)
    if (pks < 0).any() or (np.diff(pks)[within[1:] > 0] < 0).any():
        raise ValueError("pks must be non-negative and ascending within a row")
    full = lengths > 0
    last = np.zeros(lengths.size, np.int64)
    last[full] = pks[starts[full] + lengths[full] - 1]
    width = np.zeros(lengths.size, np.int64)
    width[full] = np.frexp(((last[full] + 1) // lengths[full]).astype(np.float64))[1] - 1
    np.minimum(width, MAX_LOW_BITS, out=width)
    low_bytes = (lengths * width + 7) >> 3
    high_bytes = np.where(full, (lengths + (last >> width) + 7) >> 3, 0)
    row_bytes = np.r_[0, np.cumsum(low_bytes + high_bytes)].astype(np.int64)
    plane = np.zeros(int(row_bytes[-1]) * 8, np.uint8)
    bits = np.repeat(width, lengths)
    plane[np.repeat((row_bytes[:-1] + low_bytes) * 8, lengths) + (pks >> bits) + within] = 1
    low_at = np.repeat(row_bytes[:-1] * 8, lengths) + within * bits
    for b in range(int(width.max(initial=0))):
        sel = bits > b
        plane[low_at[sel] + b] = (pks[sel] >> b) & 1
    stream = np.concatenate([np.packbits(plane, bitorder="little"), np.zeros(4, np.uint8)])
    return width.astype(np.uint8), row_bytes, stream


def _unpack_numpy(
    stream: np.ndarray, width: np.ndarray, row_bytes: np.ndarray, row_ends: np.ndarray, lengths
) -> np.ndarray:
    """`(Σ lengths,) int32`: the pks of some rows of `pack_pks`'s `stream`, row after row,
    given each row's `width`, first byte `row_bytes`, end byte `row_ends` and `lengths`
    (`(R',)` arrays)."""
    lengths = np.asarray(lengths, np.int64)
    total = int(lengths.sum())
    # Bit offsets within the query's rows fit 32 bits unless it reads some 10^8 postings.
    small, unsigned = (
        (np.int32, np.uint32) if total * MAX_LOW_BITS < 2**31 else (np.int64, np.uint64)
    )
    width = np.asarray(width).astype(small)
    first_byte = np.asarray(row_bytes).astype(np.int64)
    out_start = np.cumsum(lengths) - lengths
    index = np.arange(total, dtype=small)
    bits = np.repeat(width, lengths)
    offset = index * bits  # each pk's low bits, in bits from its row's first byte
    offset -= np.repeat((out_start * width).astype(small), lengths)
    at = np.repeat(first_byte, lengths)
    at += offset >> 3
    # Every unaligned little-endian 4-byte word of the stream, one per byte offset.
    window = np.ndarray((stream.size - 3,), "<u4", stream, 0, (1,))
    low = window[at]
    offset &= 7
    np.right_shift(low, offset.view(unsigned), out=low, casting="unsafe")
    low &= np.repeat((np.uint32(1) << width.astype(np.uint32)) - np.uint32(1), lengths)
    # The i-th set bit of a row's high bits is at `(pk >> width) + i`.
    high_start = first_byte + ((lengths * width.astype(np.int64) + 7) >> 3)
    high_bytes = np.asarray(row_ends).astype(np.int64) - high_start
    high_out = np.cumsum(high_bytes) - high_bytes
    taken = np.repeat(high_start - high_out, high_bytes)
    taken += np.arange(taken.size)
    unary = np.unpackbits(np.take(stream, taken), bitorder="little").view(bool)
    high = np.flatnonzero(unary)
    high -= np.repeat(high_out * 8 - out_start, lengths)
    high -= index
    pks = high.astype(np.int32)
    pks <<= bits
    pks |= low.view(np.int32)
    return pks


def unpack_pks(
    stream: np.ndarray, width: np.ndarray, row_bytes: np.ndarray, row_ends: np.ndarray, lengths
) -> np.ndarray:
    """`(Σ lengths,) int32`: the pks of some rows of `pack_pks`'s `stream`, row after row,
    given each row's `width`, first byte `row_bytes`, end byte `row_ends` and `lengths`
    (`(R',)` arrays)."""
    if not compiled():
        return _unpack_numpy(stream, width, row_bytes, row_ends, lengths)
    lengths = np.asarray(lengths, np.int64)
    out = np.empty(int(lengths.sum()), np.int32)
    _unpack_rows(
        np.asarray(stream, np.uint8),
        np.asarray(width, np.int64),
        np.asarray(row_bytes, np.int64),
        np.asarray(row_ends, np.int64),
        lengths,
        out,
    )
    return out


def expand_ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """`(Σ counts,) int64`: the indices `starts[i] … starts[i] + counts[i] - 1`, range
    after range."""
    counts = np.asarray(counts, np.int64)
    out = np.repeat(np.asarray(starts, np.int64) - (np.cumsum(counts) - counts), counts)
    out += np.arange(out.size)
    return out


def gather_ranges(values: np.ndarray, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """`(Σ counts,)` of `values`' dtype: `values[starts[i] : starts[i] + counts[i]]`, range
    after range."""
    starts, counts = np.asarray(starts, np.int64), np.asarray(counts, np.int64)
    if not compiled():
        return np.take(values, expand_ranges(starts, counts))
    out = np.empty(int(counts.sum()), np.asarray(values).dtype)
    _gather(np.asarray(values), starts, counts, out)
    return out


def _jit(function):
    return njit(cache=True, nogil=True)(function) if njit is not None else function


#: The trailing zero bits of every byte value (8 for 0), for the unary high parts.
_TRAILING_ZEROS = np.array([8] + [(v & -v).bit_length() - 1 for v in range(1, 256)], np.int64)


@_jit
def _unpack_rows(stream, width, row_bytes, row_ends, lengths, out):  # pragma: no cover - compiled
    trailing = _TRAILING_ZEROS
    at = 0
    for r in range(lengths.size):
        n, w, base = lengths[r], width[r], row_bytes[r]
        if n == 0:
            continue
        mask = (1 << w) - 1
        for i in range(n):  # the low bits: a 4-byte little-endian window per pk
            bit = i * w
            byte = base + (bit >> 3)
            window = (
                np.int64(stream[byte])
                | (np.int64(stream[byte + 1]) << 8)
                | (np.int64(stream[byte + 2]) << 16)
                | (np.int64(stream[byte + 3]) << 24)
            )
            out[at + i] = (window >> (bit & 7)) & mask
        high_start = base + ((n * w + 7) >> 3)
        i = 0
        for byte in range(high_start, row_ends[r]):  # the i-th set bit is at high + i
            value = np.int64(stream[byte])
            while value != 0 and i < n:
                position = (byte - high_start) * 8 + trailing[value]
                out[at + i] |= (position - i) << w
                value &= value - 1
                i += 1
        at += n


@_jit
def _gather(values, starts, counts, out):  # pragma: no cover - compiled
    at = 0
    for r in range(starts.size):
        s, n = starts[r], counts[r]
        out[at : at + n] = values[s : s + n]
        at += n
