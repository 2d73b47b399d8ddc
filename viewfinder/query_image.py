"""What the Python API accepts as an image: a file path, encoded bytes, or a pixel array.

Every form becomes the encoded bytes the engine decodes (`viewfinder.indexer.decode`), so
an image is checked against the same limits (`max_pixels`, `min_side`) and described the
same way whichever form it came in. An array is encoded losslessly (PNG), so searching with
the pixels of a file gives the hits of the file itself.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from viewfinder.indexer.decode import ImageDecodeError

#: An image as the Python API takes it: a path (`str` or `os.PathLike`) of an image file;
#: the file's bytes (JPEG, PNG, WebP, TIFF, BMP, PPM/PGM, GIF); or pixels, an `(H, W)`
#: grey or `(H, W, 3)` BGR (`(H, W, 4)` BGRA) `uint8` array, OpenCV's channel order, as
#: `cv2.imread` gives (reverse the last axis of an RGB array: `rgb[..., ::-1]`).
ImageInput = str | os.PathLike[str] | bytes | bytearray | memoryview | np.ndarray

#: Channels of an `(H, W, C)` array: grey, BGR, BGRA.
ARRAY_CHANNELS = (1, 3, 4)


@dataclass(frozen=True)
class ImageData:
    """An image's encoded bytes, and the file they were read from (None for bytes or an
    array)."""

    data: bytes
    path: Path | None = None


def encode_pixels(pixels: np.ndarray) -> bytes:
    """PNG bytes of `pixels`: `(H, W)` or `(H, W, C)` `uint8` with C in `ARRAY_CHANNELS`,
    channels in OpenCV's order (BGR, BGRA). Raises `ImageDecodeError` for any other array."""
    shape = tuple(pixels.shape)
    channels_ok = pixels.ndim == 2 or (pixels.ndim == 3 and shape[2] in ARRAY_CHANNELS)
    if pixels.dtype != np.uint8 or not channels_ok:
        raise ImageDecodeError(
            f"an image array must be (H, W) or (H, W, 3) uint8 (BGR, as cv2.imread gives), "
            f"not {shape} {pixels.dtype}"
        )
    if pixels.size == 0:
        raise ImageDecodeError(f"the image array is empty: {shape}")
    ok, encoded = cv2.imencode(
        ".png", np.ascontiguousarray(pixels), [cv2.IMWRITE_PNG_COMPRESSION, 1]
    )
    if not ok:
        raise ImageDecodeError(f"cannot encode an image array of {shape}")
    return encoded.tobytes()


def image_data(image: ImageInput) -> ImageData:
    """The encoded bytes of `image` (see `ImageInput`). Raises `ImageDecodeError` for an
    array that is not an image, `OSError` (`FileNotFoundError`…) for a file that cannot be
    read, and `TypeError` for anything else; bad bytes are found when they are decoded."""
    if isinstance(image, np.ndarray):
        return ImageData(encode_pixels(image))
    if isinstance(image, (bytes, bytearray, memoryview)):
        return ImageData(bytes(image))
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        return ImageData(path.read_bytes(), path)
    raise TypeError(
        "an image is a file path, its bytes, or a numpy array of pixels, "
        f"not {type(image).__name__}"
    )
