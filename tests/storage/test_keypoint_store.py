"""Packing of keypoint geometry and visual words."""

from __future__ import annotations

import numpy as np
import pytest

from viewfinder.storage.keypoint_store import KEYPOINT_DTYPE, pack_keypoints, unpack_keypoints


def _random_geometry(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    geometry = np.c_[rng.uniform(0, 4000, n), rng.uniform(0, 3000, n), rng.uniform(1.5, 200, n),
                     rng.uniform(0, 360, n)].astype(np.float32)
    return geometry, rng.integers(0, 1_000_000, n).astype(np.int32)


def test_sixteen_bytes_per_keypoint():
    assert KEYPOINT_DTYPE.itemsize == 16
    geometry, words = _random_geometry(37)
    assert len(pack_keypoints(geometry, words)) == 37 * 16


def test_round_trip_keeps_positions_and_words_exactly():
    geometry, words = _random_geometry(500)
    back, back_words = unpack_keypoints(pack_keypoints(geometry, words))
    assert back.shape == (500, 4) and back.dtype == np.float32
    assert back_words.shape == (500,) and back_words.dtype == np.int32
    np.testing.assert_array_equal(back[:, :2], geometry[:, :2])
    np.testing.assert_array_equal(back_words, words)


def test_round_trip_keeps_scale_and_angle_to_half_precision():
    geometry, words = _random_geometry(500)
    back, _ = unpack_keypoints(pack_keypoints(geometry, words))
    # float16: 11 significant bits, i.e. relative error ≤ 2**-11.
    np.testing.assert_allclose(back[:, 2], geometry[:, 2], rtol=2**-11)
    np.testing.assert_allclose(back[:, 3], geometry[:, 3], rtol=2**-11, atol=1e-3)


def test_extreme_words_survive():
    geometry, _ = _random_geometry(3)
    words = np.array([0, 2**31 - 1, 123456789], np.int32)
    np.testing.assert_array_equal(unpack_keypoints(pack_keypoints(geometry, words))[1], words)


def test_empty():
    data = pack_keypoints(np.zeros((0, 4), np.float32), np.zeros(0, np.int32))
    assert data == b""
    geometry, words = unpack_keypoints(data)
    assert geometry.shape == (0, 4) and words.shape == (0,)


def test_lengths_must_agree():
    geometry, words = _random_geometry(5)
    with pytest.raises(ValueError):
        pack_keypoints(geometry, words[:4])


def test_unpacked_arrays_are_writable_copies():
    geometry, words = _random_geometry(4)
    back, back_words = unpack_keypoints(pack_keypoints(geometry, words))
    back[0, 0] = -1.0
    back_words[0] = -1
