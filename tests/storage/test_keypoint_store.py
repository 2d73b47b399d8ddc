"""Packing of keypoint geometry and visual words."""

from __future__ import annotations

import numpy as np
import pytest

from viewfinder.storage.keypoint_store import (
    KEYPOINT_DTYPE,
    MAX_WORDS,
    pack_keypoints,
    repack_version_2,
    repack_version_4,
    unpack_keypoints,
)


def _random_geometry(n: int, seed: int = 0, width: float = 4000) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    geometry = np.c_[
        rng.uniform(0, width, n),
        rng.uniform(0, 0.75 * width, n),
        rng.uniform(1.5, 200, n),
        rng.uniform(0, 360, n),
    ].astype(np.float32)
    return geometry, rng.integers(0, 1_000_000, n).astype(np.int32)


def test_nine_bytes_per_keypoint_and_a_header():
    assert KEYPOINT_DTYPE.itemsize == 9
    geometry, words = _random_geometry(37)
    assert len(pack_keypoints(geometry, words)) == 4 + 37 * 9


@pytest.mark.parametrize("width", [300, 4000, 12000, 60000])
def test_positions_keep_a_sixty_five_thousandth_of_the_image(width):
    geometry, words = _random_geometry(500, width=width)
    back, back_words = unpack_keypoints(pack_keypoints(geometry, words))
    assert back.shape == (500, 4) and back.dtype == np.float32
    assert back_words.shape == (500,) and back_words.dtype == np.int32
    step = geometry[:, :2].max() / 65535
    assert np.abs(back[:, :2] - geometry[:, :2]).max() <= 0.51 * step + 1e-3
    np.testing.assert_array_equal(back_words, words)


def test_scale_within_two_percent_and_angle_within_a_degree():
    geometry, words = _random_geometry(2000)
    geometry[:3, 2] = [0.25, 1000.0, 4000.0]
    back, _ = unpack_keypoints(pack_keypoints(geometry, words))
    np.testing.assert_allclose(back[:, 2], geometry[:, 2], rtol=0.02)
    turn = np.abs((back[:, 3] - geometry[:, 3] + 180.0) % 360.0 - 180.0)
    assert turn.max() <= 360 / 512 + 1e-4
    assert ((back[:, 3] >= 0) & (back[:, 3] < 360)).all()


def test_out_of_range_scales_and_angles_saturate_or_wrap():
    geometry = np.array([[1, 1, 0.01, -90.0], [2, 2, 1e6, 720.0 + 45]], np.float32)
    back, _ = unpack_keypoints(pack_keypoints(geometry, np.zeros(2, np.int32)))
    assert back[0, 2] == pytest.approx(0.25) and back[1, 2] > 4000
    assert back[0, 3] == pytest.approx(270.0, abs=0.71) and back[1, 3] == pytest.approx(
        45.0, abs=0.71
    )


def test_non_finite_geometry_is_refused_and_negative_positions_clip_to_zero():
    geometry, words = _random_geometry(3)
    for bad in (np.nan, np.inf):
        g = geometry.copy()
        g[1, 0] = bad
        with pytest.raises(ValueError):
            pack_keypoints(g, words)
    g = geometry.copy()
    g[1, 0] = -0.4
    assert unpack_keypoints(pack_keypoints(g, words))[0][1, 0] == 0.0


def test_extreme_words_survive_and_words_past_24_bits_are_refused():
    geometry, _ = _random_geometry(4)
    words = np.array([0, MAX_WORDS - 1, 65535, 65536], np.int32)
    np.testing.assert_array_equal(unpack_keypoints(pack_keypoints(geometry, words))[1], words)
    for bad in (MAX_WORDS, -1):
        with pytest.raises(ValueError, match="visual words"):
            pack_keypoints(geometry, np.array([0, 1, 2, bad], np.int64))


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


def test_version_2_blobs_are_repacked_in_the_version_4_layout_then_the_current_one():
    geometry, words = _random_geometry(50)
    old = np.empty(
        50, [("x", "<f4"), ("y", "<f4"), ("scale", "<f2"), ("angle", "<f2"), ("word", "<i4")]
    )
    old["x"], old["y"], old["scale"], old["angle"], old["word"] = (
        geometry[:, 0],
        geometry[:, 1],
        geometry[:, 2],
        geometry[:, 3],
        words,
    )
    version_4 = repack_version_2(old.tobytes())
    assert len(version_4) == 4 + 50 * 10
    old_geometry = np.stack([old["x"], old["y"], old["scale"], old["angle"]], axis=1).astype(
        np.float32
    )
    assert repack_version_4(version_4) == pack_keypoints(old_geometry, words)
    assert repack_version_2(b"") == repack_version_4(b"") == b""


def test_version_4_blobs_keep_their_codes_and_words():
    geometry, words = _random_geometry(40)
    current = pack_keypoints(geometry, words)
    step, records = current[:4], np.frombuffer(current, KEYPOINT_DTYPE, offset=4)
    old = np.empty(
        40, [("x", "<u2"), ("y", "<u2"), ("scale", "u1"), ("angle", "u1"), ("word", "<i4")]
    )
    for name in ("x", "y", "scale", "angle"):
        old[name] = records[name]
    old["word"] = words
    assert repack_version_4(step + old.tobytes()) == current
