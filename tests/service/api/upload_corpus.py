"""Awkward uploads: broken files, odd formats and decompression bombs, made in memory."""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image


def png_bomb(side: int = 20_000) -> bytes:
    """A valid 1-bit PNG of `side`×`side` px, all black: ~50 MB of pixels in a few kB."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    row = b"\x00" * (1 + (side + 7) // 8)  # filter byte + packed bits
    compressor = zlib.compressobj(9)
    parts = [compressor.compress(row * 1000) for _ in range(side // 1000)]
    parts.append(compressor.compress(row * (side % 1000)))
    parts.append(compressor.flush())
    header = struct.pack(">IIBBBBB", side, side, 1, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", b"".join(parts))
        + chunk(b"IEND", b"")
    )


def _save(image: Image.Image, fmt: str, **kwargs: Any) -> bytes:
    out = io.BytesIO()
    image.save(out, fmt, **kwargs)
    return out.getvalue()


def exif_rotated_jpeg(photo: Path) -> bytes:
    """`photo` stored rotated by 90° with EXIF orientation 6, so that it *displays* upright."""
    image = Image.open(photo).convert("RGB")
    stored = image.transpose(
        Image.Transpose.ROTATE_90
    )  # counter-clockwise; orientation 6 turns it back
    exif = Image.Exif()
    exif[0x0112] = 6
    return _save(stored, "JPEG", quality=92, exif=exif)


def corpus(photo: Path) -> dict[str, bytes]:
    """Name → bytes of each awkward upload; `photo` is a JPEG of the collection."""
    jpeg = photo.read_bytes()
    rgb = Image.open(photo).convert("RGB")
    grey16 = cv2.imread(str(photo), cv2.IMREAD_GRAYSCALE).astype(np.uint16) * 257
    ok, png16 = cv2.imencode(".png", grey16)
    assert ok
    return {
        "empty": b"",
        "text": b"this is not an image\n" * 10,
        "truncated_jpeg": jpeg[: len(jpeg) // 3],
        "png_signature_only": b"\x89PNG\r\n\x1a\n" + b"\x00" * 64,
        "one_pixel": _save(Image.new("RGB", (1, 1), (120, 30, 200)), "PNG"),
        "flat_grey": _save(Image.new("L", (640, 480), 128), "JPEG"),
        "bomb_20000px_png": png_bomb(),
        "png_16bit": png16.tobytes(),
        "cmyk_jpeg": _save(rgb.convert("CMYK"), "JPEG", quality=92),
        "exif_rotated": exif_rotated_jpeg(photo),
        "gif": _save(rgb.convert("P", palette=Image.Palette.ADAPTIVE), "GIF"),
        "webp": _save(rgb, "WEBP", quality=90),
        "rgba_png": _save(rgb.convert("RGBA"), "PNG"),
    }
