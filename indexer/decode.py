"""Decoding image bytes into a grey-level array.

Pillow decodes every format we accept (JPEG, PNG, WebP, TIFF, BMP, PPM/PGM, GIF's first
frame) and applies the EXIF orientation tag, so coordinates always refer to the image as
a person sees it. Decoding is guarded against decompression bombs by a pixel limit that is
checked from the header, before any pixel is decoded.
"""

from __future__ import annotations

import io
import re
import warnings
from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

# Our own header check (`DecodeOptions.max_pixels`) is the decompression-bomb guard; Pillow's
# process-wide one would otherwise cap every configured limit at its own ≈ 89 Mpx.
Image.MAX_IMAGE_PIXELS = None


class ImageDecodeError(ValueError):
    """The bytes are not an image we can read (empty, truncated, unknown format, too big)."""


class ImageTooLargeError(ImageDecodeError):
    """The image declares more pixels than the configured limit (decompression bomb guard)."""


@dataclass(frozen=True)
class DecodeOptions:
    """How bytes become the grey image that features are extracted from."""

    max_side: int = 1024  # longest side after shrinking, px; 0 keeps the original size
    max_pixels: int = 100_000_000  # refuse images declaring more pixels than this (width × height)
    min_side: int = 16  # refuse images whose shorter side is below this, px


@dataclass(frozen=True)
class DecodedImage:
    """A decoded, oriented, grey image and how it relates to the original.

    `grey` is `(H, W) uint8` after shrinking; `scale` is `grey` pixels per original pixel
    (≤ 1), so original coordinates are `grey` coordinates divided by `scale`.
    """

    grey: np.ndarray
    width: int  # original (oriented) width, px
    height: int  # original (oriented) height, px
    scale: float


#: An object's default repr (`<_io.BytesIO object at 0x7f…>`), which means nothing to a reader.
_OBJECT_REPR = re.compile(r"\s*<[^<>]* object at 0x[0-9a-fA-F]+>")


def _without_reprs(message: str) -> str:
    """`message` without the default object reprs a library may have put in it."""
    return _OBJECT_REPR.sub("", message).strip()


def _to_grey_array(image: Image.Image) -> np.ndarray:
    """Convert any Pillow mode (1, L, P, RGB(A), CMYK, I;16, I, F, LA…) to `(H, W) uint8`."""
    if image.mode in ("I;16", "I;16B", "I;16L", "I;16N", "I", "F"):
        values = np.asarray(image, dtype=np.float64)
        top = 65535.0 if image.mode.startswith("I;16") else max(float(values.max()), 1.0)
        return np.clip(values * (255.0 / top), 0, 255).astype(np.uint8)
    if image.mode in ("RGBA", "LA", "PA") or (image.mode == "P" and "transparency" in image.info):
        background = Image.new("RGBA", image.size, (255, 255, 255, 255))
        background.alpha_composite(image.convert("RGBA"))
        image = background
    return np.asarray(image.convert("L"), dtype=np.uint8)


def decode_image(data: bytes, options: DecodeOptions = DecodeOptions()) -> DecodedImage:
    """Decode `data` into an oriented grey image shrunk to `options.max_side`.

    Raises `ImageDecodeError` (or its subclass `ImageTooLargeError`) for anything that is
    not a readable image of acceptable size; never another exception type for bad bytes.
    """
    if not data:
        raise ImageDecodeError("empty file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            image = Image.open(io.BytesIO(data))
            width, height = image.size
            if width * height > options.max_pixels:
                raise ImageTooLargeError(
                    f"image of {width}×{height} px exceeds the limit of {options.max_pixels} pixels"
                )
            orientation = image.getexif().get(0x0112, 1)
            oriented_w, oriented_h = (
                (height, width) if orientation in (5, 6, 7, 8) else (width, height)
            )
            if options.max_side and image.format == "JPEG":
                # DCT-domain downscaling: decodes a large JPEG several times faster.
                factor = max(oriented_w, oriented_h) / options.max_side
                if factor >= 2:
                    image.draft("L", (width // int(factor), height // int(factor)))
            image = ImageOps.exif_transpose(image)
            image.load()
            grey = _to_grey_array(image)
    except ImageDecodeError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise ImageTooLargeError(f"image exceeds the decompression-bomb limit: {exc}") from exc
    except UnidentifiedImageError as exc:
        # Pillow's message names the file object it read (`<_io.BytesIO object at 0x…>`).
        raise ImageDecodeError("cannot decode image: not a known image format") from exc
    except (
        OSError,
        SyntaxError,
        ValueError,
        EOFError,
        TypeError,
        IndexError,
        KeyError,
    ) as exc:
        raise ImageDecodeError(
            f"cannot decode image: {_without_reprs(str(exc)) or type(exc).__name__}"
        ) from exc
    if min(oriented_w, oriented_h) < options.min_side:
        raise ImageDecodeError(
            f"image of {oriented_w}×{oriented_h} px is smaller than {options.min_side} px on a side"
        )
    # Pillow's draft() may already have shrunk it; scale is relative to the oriented original.
    longest = max(grey.shape)
    target = options.max_side if options.max_side and longest > options.max_side else longest
    if target != longest:
        factor = target / longest
        size = (max(1, round(grey.shape[1] * factor)), max(1, round(grey.shape[0] * factor)))
        grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    scale = grey.shape[1] / oriented_w
    return DecodedImage(
        grey=np.ascontiguousarray(grey), width=oriented_w, height=oriented_h, scale=scale
    )
