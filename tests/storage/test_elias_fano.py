"""Elias–Fano rows (`storage.elias_fano`): the compiled decoding and gathers give the numpy
paths' arrays, which give back what was coded."""

from __future__ import annotations

import numpy as np
import pytest

from viewfinder.storage import elias_fano
from viewfinder.storage.elias_fano import gather_ranges, pack_pks, unpack_pks

needs_numba = pytest.mark.skipif(elias_fano.njit is None, reason="numba is not installed")


def _rows(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ascending distinct pks: empty ones, single pks, dense and sparse rows, and pks
    up to 2^27 (low bits capped at `MAX_LOW_BITS`)."""
    rng = np.random.default_rng(seed)
    parts, lengths = [], []
    for _ in range(300):
        n = int(rng.choice([0, 1, 2, 7, 50, 400]))
        top = int(rng.choice([n + 1, 1000, 2**20, 2**27])) if n else 1
        parts.append(np.sort(rng.choice(max(top, n), n, replace=False)))
        lengths.append(n)
    return np.concatenate(parts).astype(np.int64), np.array(lengths, np.int64)


@pytest.mark.parametrize("path", ["numpy", pytest.param("compiled", marks=needs_numba)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_any_subset_of_rows_decodes_to_its_pks(path: str, seed: int, monkeypatch) -> None:
    if path == "numpy":
        monkeypatch.setenv(elias_fano.KERNEL_VARIABLE, "numpy")
    assert elias_fano.compiled() is (path == "compiled")
    pks, lengths = _rows(seed)
    width, offsets, stream = pack_pks(pks, lengths)
    starts = np.cumsum(lengths) - lengths
    pick = np.sort(np.random.default_rng(seed).choice(lengths.size, 120, replace=False))
    got = unpack_pks(stream, width[pick], offsets[pick], offsets[pick + 1], lengths[pick])
    want = np.concatenate([pks[starts[r] : starts[r] + lengths[r]] for r in pick])
    assert got.dtype == np.int32
    np.testing.assert_array_equal(got, want)


@needs_numba
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.uint64])
def test_compiled_gathers_equal_numpy_takes(dtype: type, monkeypatch) -> None:
    rng = np.random.default_rng(3)
    values = rng.integers(0, np.iinfo(dtype).max, 5000, dtype=dtype)
    counts = rng.integers(0, 40, 200)
    starts = rng.integers(0, values.size - 40, 200)
    compiled = gather_ranges(values, starts, counts)
    monkeypatch.setenv(elias_fano.KERNEL_VARIABLE, "numpy")
    plain = gather_ranges(values, starts, counts)
    assert compiled.dtype == plain.dtype == dtype
    np.testing.assert_array_equal(compiled, plain)
    expected = np.concatenate([values[s : s + n] for s, n in zip(starts, counts, strict=True)])
    np.testing.assert_array_equal(plain, expected)
