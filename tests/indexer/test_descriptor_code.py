"""Descriptor codes: PCA projection to 8 or 4 bits per component, nearest neighbours kept,
serialisation."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from viewfinder.indexer import kernels
from viewfinder.indexer.descriptor_code import (
    DescriptorCode,
    DescriptorCodeOptions,
    train_descriptor_code,
)

EIGHT_BITS = DescriptorCodeOptions(bits=8)


@pytest.fixture(scope="module")
def descriptors() -> np.ndarray:
    """RootSIFT-like data: non-negative, unit norm, most variance in a few directions."""
    rng = np.random.default_rng(3)
    basis = rng.standard_normal((8, 128))
    x = np.abs(rng.standard_normal((4000, 8)) @ basis + 0.05 * rng.standard_normal((4000, 128)))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_eight_bit_codes_are_int8_with_the_chosen_width(descriptors):
    code = train_descriptor_code(descriptors, DescriptorCodeOptions(dims=16, bits=8))
    out = code.encode(descriptors[:100])
    assert out.dtype == np.int8 and out.shape == (100, 16)
    assert code.dims == 16 and code.components.shape == (16, 128)
    # Orthonormal projection rows.
    assert np.allclose(code.components @ code.components.T, np.eye(16), atol=1e-4)
    # The coverage quantile fits in range: few codes saturate.
    assert np.mean(np.abs(code.encode(descriptors)) == 127) < 0.01


def test_eight_bit_codes_keep_nearest_neighbours(descriptors):
    code = train_descriptor_code(descriptors, EIGHT_BITS)
    rng = np.random.default_rng(5)
    base = descriptors[:200]
    noisy = base + 0.01 * rng.standard_normal(base.shape).astype(np.float32)
    a, b = code.encode(noisy).astype(np.float32), code.encode(base).astype(np.float32)
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    assert np.mean(d.argmin(axis=1) == np.arange(200)) > 0.95


@pytest.mark.parametrize("bits", [4, 8])
def test_encoding_is_chunked_consistently(descriptors, bits):
    code = train_descriptor_code(descriptors, DescriptorCodeOptions(bits=bits))
    assert np.array_equal(code.encode(descriptors, chunk=333), code.encode(descriptors))
    assert code.encode(np.zeros((0, 128), np.float32)).shape == (0, code.width)


def test_round_trip_and_version(descriptors):
    code = train_descriptor_code(descriptors, DescriptorCodeOptions(dims=8, bits=8))
    again = DescriptorCode.from_bytes(code.to_bytes())
    assert again.scale == code.scale
    assert np.array_equal(again.encode(descriptors), code.encode(descriptors))
    bad = DescriptorCode(code.mean, code.components, code.scale)
    data = bytearray(bad.to_bytes())
    with pytest.raises(zipfile.BadZipFile):
        DescriptorCode.from_bytes(bytes(data[:20]))


def test_training_is_deterministic(descriptors):
    a = train_descriptor_code(descriptors).encode(descriptors[:50])
    b = train_descriptor_code(descriptors).encode(descriptors[:50])
    assert np.array_equal(a, b)


@pytest.mark.parametrize(
    "kwargs", [{"dims": 0}, {"dims": 129}, {"coverage": 0.4}, {"coverage": 1.5}]
)
def test_invalid_options_raise(kwargs):
    with pytest.raises(ValueError):
        DescriptorCodeOptions(**kwargs)


def test_too_little_training_data_or_wrong_width_raises(descriptors):
    with pytest.raises(ValueError):
        train_descriptor_code(descriptors[:10], DescriptorCodeOptions(dims=32))
    code = train_descriptor_code(descriptors, DescriptorCodeOptions(dims=8))
    with pytest.raises(ValueError):
        code.encode(np.zeros((3, 64), np.float32))


# -- 4-bit codes ------------------------------------------------------------------------------
def test_four_bit_codes_pack_two_components_per_byte(descriptors):
    code = train_descriptor_code(descriptors, DescriptorCodeOptions(dims=16, bits=4))
    out = code.encode(descriptors[:100])
    assert out.dtype == np.int8 and out.shape == (100, 8) and code.width == 8
    assert np.asarray(code.scale).shape == (16,)
    values = code.decode(out)
    assert values.shape == (100, 16)
    # Every component's own coverage quantile fits: each saturates rarely.
    levels = np.rint(values * code.scale)
    assert np.all(np.abs(levels) <= 7)
    assert np.all(
        np.mean(np.abs(code.decode(code.encode(descriptors)) * code.scale) >= 7, axis=0) < 0.01
    )


def test_four_bit_decode_is_the_rounded_projection(descriptors):
    code = train_descriptor_code(descriptors, DescriptorCodeOptions(dims=8, bits=4))
    y = (descriptors[:300] - code.mean) @ code.components.T
    expected = np.clip(np.rint(y * code.scale), -7, 7) / code.scale
    np.testing.assert_allclose(code.decode(code.encode(descriptors[:300])), expected, rtol=1e-6)


def test_four_bit_codes_keep_nearest_neighbours_and_round_trip(descriptors):
    code = train_descriptor_code(descriptors, DescriptorCodeOptions(dims=32, bits=4))
    rng = np.random.default_rng(5)
    base = descriptors[:200]
    noisy = base + 0.01 * rng.standard_normal(base.shape).astype(np.float32)
    a, b = code.decode(code.encode(noisy)), code.decode(code.encode(base))
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    assert np.mean(d.argmin(axis=1) == np.arange(200)) > 0.9
    again = DescriptorCode.from_bytes(code.to_bytes())
    assert again.bits == 4 and np.array_equal(again.scale, code.scale)
    assert np.array_equal(again.encode(descriptors), code.encode(descriptors))


def test_eight_bit_decode_is_the_code_values(descriptors):
    code = train_descriptor_code(descriptors, DescriptorCodeOptions(dims=8, bits=8))
    out = code.encode(descriptors[:10])
    assert np.array_equal(code.decode(out), out.astype(np.float32))


def test_a_version_1_code_still_loads(descriptors):
    import io

    code = train_descriptor_code(descriptors, DescriptorCodeOptions(dims=8, bits=8))
    buffer = io.BytesIO()
    np.savez(
        buffer,
        version=np.int64(1),
        mean=code.mean,
        components=code.components,
        scale=np.float64(code.scale),
    )
    old = DescriptorCode.from_bytes(buffer.getvalue())
    assert old.bits == 8 and np.array_equal(old.encode(descriptors), code.encode(descriptors))


@pytest.mark.parametrize("kwargs", [{"bits": 2}, {"bits": 4, "dims": 7}])
def test_invalid_widths_raise(kwargs):
    with pytest.raises(ValueError):
        DescriptorCodeOptions(**kwargs)


@pytest.mark.parametrize("bits", [4, 8])
def test_the_compiled_decode_gives_the_numpy_values(descriptors, bits, monkeypatch):
    code = train_descriptor_code(descriptors, DescriptorCodeOptions(dims=32, bits=bits))
    codes = code.encode(descriptors)[::-3]  # not contiguous
    decoded = code.decode(codes)
    assert decoded.dtype == np.float32 and decoded.flags.writeable
    assert not np.shares_memory(decoded, codes)
    monkeypatch.setenv(kernels.KERNEL_VARIABLE, "numpy")
    np.testing.assert_array_equal(decoded, code.decode(codes))  # bit for bit
    assert code.decode(codes[:0]).shape == (0, 32)
