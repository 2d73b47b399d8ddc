"""SIFT / RootSIFT extraction, coordinates in original pixels, caps and regions."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic_scenes import encode_png, textured_scene

from viewfinder.indexer.decode import DecodeOptions, ImageDecodeError, decode_image
from viewfinder.indexer.features import (
    FeatureOptions,
    Features,
    extract_features,
    extract_from_grey,
    root_sift,
)

FULL = FeatureOptions(decode=DecodeOptions(max_side=0))


@pytest.fixture(scope="module")
def scene() -> np.ndarray:
    return textured_scene(21)


@pytest.fixture(scope="module")
def features(scene) -> Features:
    return extract_features(encode_png(scene), FULL)


def test_shapes_and_dtypes(features, scene):
    assert features.num_features > 100
    assert (
        features.keypoints.shape == (features.num_features, 4)
        and features.keypoints.dtype == np.float32
    )
    assert features.descriptors.shape == (features.num_features, 128)
    assert features.descriptors.dtype == np.float32
    assert (features.width, features.height) == (scene.shape[1], scene.shape[0])
    x, y, size, angle = features.keypoints.T
    assert np.all((x >= -0.5) & (x < scene.shape[1]) & (y >= -0.5) & (y < scene.shape[0]))
    assert np.all(size > 0) and np.all((angle >= 0) & (angle <= 360))


def test_root_sift_rows_are_unit_and_non_negative(features):
    d = features.descriptors.astype(np.float64)
    assert np.all(d >= 0)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)


def test_root_sift_function():
    rng = np.random.default_rng(0)
    raw = rng.integers(0, 200, (50, 128)).astype(np.float32)
    raw[3] = 0.0
    out = root_sift(raw)
    assert out.dtype == np.float32 and out.shape == raw.shape
    np.testing.assert_allclose(np.linalg.norm(out[np.arange(50) != 3], axis=1), 1.0, atol=1e-5)
    assert np.all(out[3] == 0) and np.all(np.isfinite(out))
    expected = np.sqrt(raw / raw.sum(axis=1, keepdims=True).clip(1e-12))
    np.testing.assert_allclose(out[np.arange(50) != 3], expected[np.arange(50) != 3], rtol=1e-5)
    # Hellinger kernel: dot products of RootSIFT = Σ √(p·q) of L1-normalised SIFT.
    p = raw[0] / raw[0].sum()
    q = raw[1] / raw[1].sum()
    assert float(out[0] @ out[1]) == pytest.approx(float(np.sqrt(p * q).sum()), rel=1e-5)


def test_plain_sift_when_root_sift_is_off(scene, features):
    plain = extract_features(encode_png(scene), FeatureOptions(root_sift=False, decode=FULL.decode))
    np.testing.assert_array_equal(plain.keypoints, features.keypoints)
    assert np.linalg.norm(plain.descriptors, axis=1).min() > 100  # OpenCV scales SIFT to ≈ 512
    np.testing.assert_allclose(root_sift(plain.descriptors), features.descriptors, atol=1e-6)


def test_keypoints_are_in_original_pixels_when_the_image_is_shrunk(scene):
    """A 2× pixel-replicated copy shrunk back by 2 is exactly the scene again, so its
    features are the scene's, mapped to the copy's pixels: x' = 2x + ½ (pixel centres)."""
    big = np.repeat(np.repeat(scene, 2, axis=0), 2, axis=1)
    decoded = decode_image(encode_png(big), DecodeOptions(max_side=scene.shape[1]))
    np.testing.assert_array_equal(decoded.grey, scene)  # the premise
    small = extract_features(encode_png(scene), FULL)
    shrunk = extract_features(
        encode_png(big), FeatureOptions(decode=DecodeOptions(max_side=scene.shape[1]))
    )
    assert (shrunk.width, shrunk.height) == (big.shape[1], big.shape[0])
    assert shrunk.num_features == small.num_features
    np.testing.assert_allclose(shrunk.keypoints[:, :2], 2 * small.keypoints[:, :2] + 0.5, atol=1e-3)
    np.testing.assert_allclose(shrunk.keypoints[:, 2], 2 * small.keypoints[:, 2], rtol=1e-5)
    np.testing.assert_array_equal(shrunk.keypoints[:, 3], small.keypoints[:, 3])
    np.testing.assert_array_equal(shrunk.descriptors, small.descriptors)


def _blob_image(cx: float, cy: float, sigma: float, size=(640, 480)) -> np.ndarray:
    w, h = size
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    blob = np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2))
    return np.clip(60 + 160 * blob, 0, 255).round().astype(np.uint8)


@pytest.mark.parametrize("max_side", [0, 320, 200])
def test_a_known_blob_is_found_where_it_is(max_side):
    cx, cy = 401.0, 297.0
    image = _blob_image(cx, cy, sigma=8.0)
    found = extract_features(
        encode_png(image), FeatureOptions(decode=DecodeOptions(max_side=max_side))
    )
    assert found.num_features >= 1
    distance = np.hypot(found.keypoints[:, 0] - cx, found.keypoints[:, 1] - cy)
    best = int(np.argmin(distance))
    assert distance[best] < 1.5
    # SIFT's size (diameter) of a blob of σ = 8 px: about 2·√2·σ·(something ≈ 1–2), in original px.
    assert 10.0 < found.keypoints[best, 2] < 60.0


@pytest.mark.parametrize("max_side, scale", [(0, 1.0), (1024, 1.0), (320, 0.5), (160, 0.25)])
def test_features_report_the_detection_scale(max_side, scale):
    found = extract_features(
        encode_png(_blob_image(300.0, 240.0, sigma=8.0)),
        FeatureOptions(decode=DecodeOptions(max_side=max_side)),
    )
    assert found.scale == pytest.approx(scale)
    assert found.within((0, 0, 10, 10)).scale == found.scale  # a region keeps it


def test_features_of_a_flat_shrunk_image_report_the_scale():
    empty = extract_features(
        encode_png(np.full((240, 320), 128, np.uint8)),
        FeatureOptions(decode=DecodeOptions(max_side=160)),
    )
    assert empty.num_features == 0 and empty.scale == pytest.approx(0.5)


def test_blob_scale_is_independent_of_shrinking():
    image = _blob_image(300.0, 240.0, sigma=8.0)
    sizes = []
    for max_side in (0, 320):
        found = extract_features(
            encode_png(image), FeatureOptions(decode=DecodeOptions(max_side=max_side))
        )
        best = np.argmin(np.hypot(found.keypoints[:, 0] - 300, found.keypoints[:, 1] - 240))
        sizes.append(float(found.keypoints[best, 2]))
    assert sizes[1] == pytest.approx(sizes[0], rel=0.15)


@pytest.mark.parametrize("cap", [1, 50, 120])
def test_max_keypoints_is_respected(scene, features, cap):
    capped = extract_features(
        encode_png(scene), FeatureOptions(max_keypoints=cap, decode=FULL.decode)
    )
    assert capped.num_features == cap < features.num_features
    assert capped.descriptors.shape == (cap, 128)
    # The kept keypoints are among the uncapped ones.
    full = {tuple(np.round(k, 3)) for k in features.keypoints.tolist()}
    assert sum(tuple(np.round(k, 3)) in full for k in capped.keypoints.tolist()) >= 0.9 * cap


def test_zero_max_keypoints_keeps_all(scene, features):
    unlimited = extract_features(
        encode_png(scene), FeatureOptions(max_keypoints=0, decode=FULL.decode)
    )
    assert unlimited.num_features >= features.num_features


def test_within_keeps_exactly_the_features_in_the_roi(features):
    roi = (50.0, 40.0, 200.0, 180.0)
    inside = features.within(roi)
    x, y = features.keypoints[:, 0], features.keypoints[:, 1]
    keep = (x >= 50) & (x < 200) & (y >= 40) & (y < 180)
    assert 0 < inside.num_features == int(keep.sum()) < features.num_features
    np.testing.assert_array_equal(inside.keypoints, features.keypoints[keep])
    np.testing.assert_array_equal(inside.descriptors, features.descriptors[keep])
    assert (inside.width, inside.height) == (features.width, features.height)


def test_within_an_empty_or_whole_roi(features):
    assert features.within((10, 10, 10, 10)).num_features == 0
    assert features.within((-1, -1, 1e9, 1e9)).num_features == features.num_features


def test_a_flat_image_has_no_features():
    decoded = decode_image(encode_png(np.full((240, 320), 128, np.uint8)))
    empty = extract_from_grey(decoded)
    assert empty.num_features == 0
    assert empty.keypoints.shape == (0, 4) and empty.descriptors.shape == (0, 128)
    assert empty.keypoints.dtype == empty.descriptors.dtype == np.float32
    assert (empty.width, empty.height) == (320, 240)


def test_extraction_is_deterministic(scene, features):
    again = extract_features(encode_png(scene), FULL)
    np.testing.assert_array_equal(again.keypoints, features.keypoints)
    np.testing.assert_array_equal(again.descriptors, features.descriptors)


def test_bad_bytes_raise_image_decode_error():
    with pytest.raises(ImageDecodeError):
        extract_features(b"not an image")


def test_jpeg_with_exif_rotation_reports_viewer_coordinates():
    """Features of a rotated-by-EXIF JPEG sit where they are in the upright picture."""
    import io

    from PIL import Image

    upright = _blob_image(100.0, 300.0, sigma=8.0, size=(240, 400))  # portrait, blob at (100, 300)
    stored = np.rot90(upright, 1)  # what a camera held sideways stores; orientation 6 undoes it
    exif = Image.Exif()
    exif[0x0112] = 6
    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(stored)).save(out, "JPEG", quality=95, exif=exif)
    found = extract_features(out.getvalue(), FeatureOptions(decode=DecodeOptions(max_side=0)))
    assert (found.width, found.height) == (240, 400)
    assert np.hypot(found.keypoints[:, 0] - 100, found.keypoints[:, 1] - 300).min() < 1.5


def test_the_grey_image_is_kept_when_asked_and_cached_without_loss(scene, features, tmp_path):
    from viewfinder.indexer.image_files import load_features, save_features

    assert features.grey is None and features.grey_scale == 1.0
    kept = extract_features(encode_png(scene), FULL, grey_side=160)
    assert max(kept.grey.shape) == 160 and kept.grey.dtype == np.uint8
    assert kept.grey_scale == pytest.approx(160 / scene.shape[1])
    np.testing.assert_array_equal(kept.keypoints, features.keypoints)  # the features alike
    whole = extract_features(encode_png(scene), FULL, grey_side=10_000)  # never enlarged
    np.testing.assert_array_equal(whole.grey, scene)
    assert kept.within((0, 0, 100, 100)).grey is kept.grey  # a region keeps the picture
    save_features(tmp_path / "f.npz", kept, seconds=0.5, grey_side=160)
    again, extra = load_features(tmp_path / "f.npz")
    np.testing.assert_array_equal(again.grey, kept.grey)
    assert extra == {"seconds": 0.5, "grey_side": 160.0}
    save_features(tmp_path / "g.npz", features, seconds=0.5)
    assert load_features(tmp_path / "g.npz")[0].grey is None
