"""Decoding bytes of every accepted format into an oriented, shrunk grey image."""

from __future__ import annotations

import io
import struct
import time
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image
from synthetic_scenes import textured_scene

from viewfinder.indexer.decode import (
    DecodedImage,
    DecodeOptions,
    ImageDecodeError,
    ImageTooLargeError,
    decode_image,
)

W, H = 320, 240
FULL = DecodeOptions(max_side=0)


def _rgb(seed: int = 0, size: tuple[int, int] = (W, H)) -> np.ndarray:
    """A colour `(H, W, 3) uint8` image: three different scenes as channels."""
    return np.dstack([textured_scene(seed + c, size) for c in range(3)])


def _pil_bytes(image: Image.Image, fmt: str, **params) -> bytes:
    out = io.BytesIO()
    image.save(out, fmt, **params)
    return out.getvalue()


def _grey_of(rgb: np.ndarray) -> np.ndarray:
    return np.asarray(Image.fromarray(rgb).convert("L"))


def _mean_abs(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).mean())


LOSSLESS = {
    "png": lambda im: _pil_bytes(im, "PNG"),
    "webp": lambda im: _pil_bytes(im, "WEBP", lossless=True),
    "tiff": lambda im: _pil_bytes(im, "TIFF"),
    "bmp": lambda im: _pil_bytes(im, "BMP"),
    "ppm": lambda im: _pil_bytes(im, "PPM"),
}


@pytest.mark.parametrize("fmt", sorted(LOSSLESS))
def test_lossless_colour_formats_decode_to_exact_grey(fmt):
    rgb = _rgb()
    decoded = decode_image(LOSSLESS[fmt](Image.fromarray(rgb)), FULL)
    assert isinstance(decoded, DecodedImage)
    assert decoded.grey.shape == (H, W) and decoded.grey.dtype == np.uint8
    assert (decoded.width, decoded.height, decoded.scale) == (W, H, 1.0)
    np.testing.assert_array_equal(decoded.grey, _grey_of(rgb))


@pytest.mark.parametrize(
    "encode",
    [
        lambda g: _pil_bytes(Image.fromarray(g), "PPM"),  # Pillow writes mode L as PGM (P5)
        lambda g: cv2.imencode(".pgm", g)[1].tobytes(),
        lambda g: cv2.imencode(".png", g)[1].tobytes(),
        lambda g: cv2.imencode(".tiff", g)[1].tobytes(),
    ],
    ids=["pgm-pillow", "pgm-cv2", "png-cv2", "tiff-cv2"],
)
def test_grey_formats_decode_exactly(encode):
    grey = textured_scene(3)
    data = encode(grey)
    decoded = decode_image(data, FULL)
    np.testing.assert_array_equal(decoded.grey, grey)


def test_pgm_bytes_are_pgm():
    assert _pil_bytes(Image.fromarray(textured_scene(3)), "PPM")[:2] == b"P5"


@pytest.mark.parametrize("fmt, params", [("JPEG", {"quality": 95}), ("WEBP", {"quality": 90})])
def test_lossy_formats_decode_to_close_grey(fmt, params):
    rgb = _rgb()
    decoded = decode_image(_pil_bytes(Image.fromarray(rgb), fmt, **params), FULL)
    assert decoded.grey.shape == (H, W) and (decoded.width, decoded.height) == (W, H)
    assert _mean_abs(decoded.grey, _grey_of(rgb)) < 4.0


def test_cv2_jpeg_bytes():
    grey = textured_scene(4)
    decoded = decode_image(
        cv2.imencode(".jpg", grey, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes(), FULL
    )
    assert decoded.grey.shape == (H, W) and _mean_abs(decoded.grey, grey) < 4.0


# -- orientation ------------------------------------------------------------------------
def _jpeg_with_orientation(stored: np.ndarray, orientation: int) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = orientation
    return _pil_bytes(Image.fromarray(stored), "JPEG", quality=95, exif=exif)


@pytest.mark.parametrize("orientation, turns", [(6, -1), (8, 1), (3, 2), (1, 0)])
def test_exif_orientation_is_applied(orientation, turns):
    """6: the viewer turns the stored pixels 90° clockwise; 8: anticlockwise; 3: 180°."""
    stored = textured_scene(5)  # 320 wide, 240 high as stored
    decoded = decode_image(_jpeg_with_orientation(stored, orientation), FULL)
    expected = np.rot90(stored, turns)
    assert decoded.grey.shape == expected.shape
    assert (decoded.width, decoded.height) == (expected.shape[1], expected.shape[0])
    assert _mean_abs(decoded.grey, expected) < 4.0
    if turns % 2:
        assert _mean_abs(decoded.grey, np.rot90(stored, -turns)) > 20.0  # the other way round


def test_orientation_with_shrinking_reports_oriented_original_size():
    decoded = decode_image(
        _jpeg_with_orientation(textured_scene(5), 6), DecodeOptions(max_side=160)
    )
    assert decoded.grey.shape == (160, 120)
    assert (decoded.width, decoded.height) == (240, 320) and decoded.scale == pytest.approx(0.5)


def test_png_exif_orientation_is_applied():
    stored = textured_scene(6)
    exif = Image.Exif()
    exif[0x0112] = 8
    decoded = decode_image(_pil_bytes(Image.fromarray(stored), "PNG", exif=exif), FULL)
    np.testing.assert_array_equal(decoded.grey, np.rot90(stored, 1))


# -- shrinking ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "max_side, shape",
    [(160, (120, 160)), (100, (75, 100)), (320, (240, 320)), (1000, (240, 320)), (0, (240, 320))],
)
def test_shrinks_to_max_side(max_side, shape):
    grey = textured_scene(7)
    decoded = decode_image(
        cv2.imencode(".png", grey)[1].tobytes(), DecodeOptions(max_side=max_side)
    )
    assert decoded.grey.shape == shape and decoded.grey.flags["C_CONTIGUOUS"]
    assert (decoded.width, decoded.height) == (W, H)
    assert decoded.scale == pytest.approx(shape[1] / W)


def test_shrinking_a_large_jpeg_matches_area_resampling():
    big = textured_scene(8, (1280, 960))
    data = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    decoded = decode_image(data, DecodeOptions(max_side=320))
    assert decoded.grey.shape == (240, 320)
    assert (decoded.width, decoded.height) == (1280, 960) and decoded.scale == pytest.approx(0.25)
    reference = cv2.resize(big, (320, 240), interpolation=cv2.INTER_AREA)
    assert _mean_abs(decoded.grey, reference) < 6.0


def test_shrinking_a_portrait_image_bounds_its_height():
    decoded = decode_image(
        cv2.imencode(".png", textured_scene(9, (200, 500)))[1].tobytes(),
        DecodeOptions(max_side=250),
    )
    assert decoded.grey.shape == (250, 100) and decoded.scale == pytest.approx(0.5)


# -- modes ----------------------------------------------------------------------------------
@pytest.mark.parametrize("encoder", ["pillow", "cv2"])
def test_sixteen_bit_png_is_scaled_to_eight_bits(encoder):
    rng = np.random.default_rng(1)
    values = rng.integers(0, 65536, (H, W)).astype(np.uint16)
    values[0, 0], values[0, 1] = 0, 65535
    data = (
        _pil_bytes(Image.fromarray(values), "PNG")
        if encoder == "pillow"
        else cv2.imencode(".png", values)[1].tobytes()
    )
    decoded = decode_image(data, FULL)
    assert decoded.grey.shape == (H, W) and decoded.grey.dtype == np.uint8
    expected = (values.astype(np.float64) * 255.0 / 65535.0).astype(np.uint8)
    assert np.abs(decoded.grey.astype(int) - expected).max() <= 1
    assert decoded.grey[0, 0] == 0 and decoded.grey[0, 1] == 255


def test_sixteen_bit_colour_png():
    values = np.dstack([textured_scene(s) for s in range(3)]).astype(np.uint16) * 257
    decoded = decode_image(cv2.imencode(".png", values)[1].tobytes(), FULL)
    assert decoded.grey.shape == (H, W) and decoded.grey.dtype == np.uint8
    assert decoded.grey.std() > 10


def test_cmyk_jpeg():
    rgb = _rgb(10)
    cmyk = Image.fromarray(rgb).convert("CMYK")
    data = _pil_bytes(cmyk, "JPEG", quality=95)
    assert Image.open(io.BytesIO(data)).mode == "CMYK"
    decoded = decode_image(data, FULL)
    assert decoded.grey.shape == (H, W)
    assert _mean_abs(decoded.grey, np.asarray(Image.open(io.BytesIO(data)).convert("L"))) < 1.0
    assert _mean_abs(decoded.grey, _grey_of(rgb)) < 8.0


def test_cmyk_jpeg_shrunk():
    data = _pil_bytes(Image.fromarray(_rgb(11, (1280, 960))).convert("CMYK"), "JPEG")
    decoded = decode_image(data, DecodeOptions(max_side=320))
    assert decoded.grey.shape == (240, 320) and decoded.scale == pytest.approx(0.25)


def test_palette_png_with_transparency_composites_on_white():
    index = np.zeros((H, W), np.uint8)
    index[:, W // 2 :] = 1
    image = Image.fromarray(index, "P")
    image.putpalette([0, 0, 0, 100, 100, 100] + [0] * 762)
    data = _pil_bytes(image, "PNG", transparency=0)
    decoded = decode_image(data, FULL)
    assert np.all(decoded.grey[:, : W // 2] == 255)  # transparent black → white background
    assert np.all(decoded.grey[:, W // 2 :] == 100)


def test_opaque_palette_png():
    index = (textured_scene(12) // 64).astype(np.uint8)
    image = Image.fromarray(index, "P")
    image.putpalette([0, 0, 0, 80, 80, 80, 160, 160, 160, 240, 240, 240] + [0] * 756)
    decoded = decode_image(_pil_bytes(image, "PNG"), FULL)
    np.testing.assert_array_equal(decoded.grey, index.astype(np.int64) * 80)


@pytest.mark.parametrize("mode", ["RGBA", "LA"])
def test_alpha_is_composited_on_white(mode):
    grey = np.full((H, W), 50, np.uint8)
    alpha = np.zeros((H, W), np.uint8)
    alpha[:, W // 2 :] = 255
    alpha[: H // 2, W // 2 :] = 128
    planes = [grey, grey, grey, alpha] if mode == "RGBA" else [grey, alpha]
    data = _pil_bytes(Image.fromarray(np.dstack(planes), mode), "PNG")
    decoded = decode_image(data, FULL)
    assert np.all(decoded.grey[:, : W // 2] == 255)
    assert np.all(decoded.grey[H // 2 :, W // 2 :] == 50)
    assert np.all(
        np.abs(decoded.grey[: H // 2, W // 2 :].astype(int) - 152) <= 2
    )  # 50·a + 255·(1−a)


def test_one_bit_png():
    bits = textured_scene(13) > 127
    decoded = decode_image(_pil_bytes(Image.fromarray(bits), "PNG"), FULL)
    np.testing.assert_array_equal(decoded.grey, np.where(bits, 255, 0))


def test_gif_decodes_its_first_frame():
    frames = [Image.fromarray(textured_scene(s)).convert("P") for s in (14, 15)]
    data = _pil_bytes(frames[0], "GIF", save_all=True, append_images=frames[1:])
    assert getattr(Image.open(io.BytesIO(data)), "n_frames", 1) == 2
    decoded = decode_image(data, FULL)
    assert decoded.grey.shape == (H, W)
    first = np.asarray(Image.open(io.BytesIO(data)).convert("L"))
    np.testing.assert_array_equal(decoded.grey, first)


# -- refusals -----------------------------------------------------------------------------------
def _truncated_jpeg() -> bytes:
    data = cv2.imencode(".jpg", textured_scene(16))[1].tobytes()
    return data[: len(data) // 2]


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"hello, world\n",
        b"\x00" * 1000,
        bytes(np.random.default_rng(0).integers(0, 256, 4096, np.uint8)),
        b"\xff\xd8\xff\xe0",
        b"\x89PNG\r\n\x1a\n",
        b"GIF89a",
        b"BM",
    ],
    ids=["empty", "text", "zeros", "random", "jpeg-magic", "png-magic", "gif-magic", "bmp-magic"],
)
def test_bad_bytes_raise_image_decode_error(data):
    with pytest.raises(ImageDecodeError):
        decode_image(data)


def test_truncated_jpeg_raises_image_decode_error():
    with pytest.raises(ImageDecodeError):
        decode_image(_truncated_jpeg())


def test_truncated_png_raises_image_decode_error():
    data = cv2.imencode(".png", textured_scene(17))[1].tobytes()
    with pytest.raises(ImageDecodeError):
        decode_image(data[: len(data) // 2])


def test_too_large_is_a_decode_error():
    assert issubclass(ImageTooLargeError, ImageDecodeError)


def _png_header_only(width: int, height: int, bit_depth: int = 1, colour_type: int = 0) -> bytes:
    """A PNG that declares `width × height` pixels but holds almost no pixel data, so
    anything that tried to decode it would fail differently (or take very long)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\x00" * 64))
        + chunk(b"IEND", b"")
    )


def test_twenty_thousand_square_png_is_refused_from_its_header():
    data = _png_header_only(20_000, 20_000)
    start = time.perf_counter()
    with pytest.raises(ImageTooLargeError):
        decode_image(data)
    assert time.perf_counter() - start < 1.0


def test_real_twenty_thousand_square_one_bit_png_is_refused():
    image = Image.new("1", (20_000, 20_000))
    data = _pil_bytes(image, "PNG", compress_level=1)
    start = time.perf_counter()
    with pytest.raises(ImageTooLargeError):
        decode_image(data)
    assert time.perf_counter() - start < 1.0


def test_configured_pixel_limit():
    data = cv2.imencode(".png", textured_scene(18))[1].tobytes()
    with pytest.raises(ImageTooLargeError):
        decode_image(data, DecodeOptions(max_pixels=W * H - 1))
    assert decode_image(data, DecodeOptions(max_pixels=W * H)).grey.shape == (H, W)


def test_configured_pixel_limit_above_pillows_own_limit_is_honoured():
    """`max_pixels` is the limit; Pillow's default bomb guard (≈ 89 Mpx) must not refuse
    an image the options allow."""
    data = _png_header_only(10_000, 10_000)  # 100 Mpx: declared, then truncated
    with pytest.raises(ImageDecodeError) as info:
        decode_image(data, DecodeOptions(max_pixels=200_000_000, max_side=64))
    assert not isinstance(info.value, ImageTooLargeError), info.value
    assert "bomb" not in str(info.value), info.value


@pytest.mark.parametrize("size", [(1, 1), (15, 200), (200, 15)])
def test_too_small_raises(size):
    data = _pil_bytes(Image.new("L", size, 128), "PNG")
    with pytest.raises(ImageDecodeError, match="smaller"):
        decode_image(data)


def test_minimum_side_is_accepted():
    assert decode_image(_pil_bytes(Image.new("L", (16, 16), 128), "PNG")).grey.shape == (16, 16)


def test_mutated_files_only_ever_raise_image_decode_error():
    """Seeded fuzzing: flipped bytes, truncations and scribbled headers of every format
    either decode or raise `ImageDecodeError`, never another exception."""
    small = _rgb(30, (64, 48))
    exif = Image.Exif()
    exif[0x0112] = 6
    samples = [
        _pil_bytes(Image.fromarray(small), fmt, **params)
        for fmt, params in [
            ("JPEG", {"exif": exif}),
            ("PNG", {"exif": exif}),
            ("WEBP", {"exif": exif}),
            ("TIFF", {}),
            ("BMP", {}),
            ("GIF", {}),
            ("PPM", {}),
        ]
    ]
    rng = np.random.default_rng(0)
    options = DecodeOptions(min_side=1)
    for data in samples:
        for trial in range(40):
            b = bytearray(data)
            if trial % 3 == 0:
                for _ in range(int(rng.integers(1, 6))):
                    b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
            elif trial % 3 == 1:
                b = b[: int(rng.integers(1, len(b)))]
            else:
                i = int(rng.integers(0, min(len(b), 200)))
                b[i : i + 4] = rng.integers(0, 256, 4).astype(np.uint8).tobytes()
            try:
                decoded = decode_image(bytes(b), options)
            except ImageDecodeError:
                continue
            assert decoded.grey.dtype == np.uint8 and decoded.grey.ndim == 2
