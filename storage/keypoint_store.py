"""Packing of per-image keypoint geometry and visual words into one blob.

Geometry is quantised to what verification can tell apart, 9 bytes per keypoint:

- position `x`, `y`: `uint16` in steps of `max(x, y) / 65535` px, the step stored once
  per blob as a `float32` header (0.06 px for a 4,000 px photo); negative positions (a
  keypoint refined a fraction of a pixel outside the image) are kept at 0;
- scale: `uint8` on a log scale, `SCALE_STEPS_PER_OCTAVE` steps per octave from
  `MIN_SCALE` px (about ±2 % of the scale, far below a Hough scale bin);
- angle: `uint8`, 256 steps per turn (±0.7°);
- visual word: 24 bits (`uint16` low part, `uint8` high part): up to `MAX_WORDS` words,
  beyond any tree worth training (10⁶ leaves take 20 bits).
"""

from __future__ import annotations

import numpy as np

#: One keypoint record (after the 4-byte header of a blob).
KEYPOINT_DTYPE = np.dtype(
    [
        ("x", "<u2"),
        ("y", "<u2"),
        ("scale", "u1"),
        ("angle", "u1"),
        ("word_low", "<u2"),
        ("word_high", "u1"),
    ]
)
#: Words a keypoint record can name: ids `0 … MAX_WORDS - 1`.
MAX_WORDS = 1 << 24
#: Smallest scale (px) the log-scale code represents; codes run up to MIN_SCALE·2^(255/steps).
MIN_SCALE = 0.25
#: Steps of the scale code per octave (the range reaches 0.25 · 2^14.2 ≈ 4,700 px).
SCALE_STEPS_PER_OCTAVE = 18
_HEADER = np.dtype("<f4")


def pack_keypoints(keypoints: np.ndarray, words: np.ndarray) -> bytes:
    """`(N, 4) float32` geometry (x, y, scale px, angle °) and `(N,) int` words in
    `[0, MAX_WORDS)` → bytes (4 + 9·N bytes; empty for N = 0)."""
    if keypoints.shape[0] != words.shape[0]:
        raise ValueError("keypoints and words differ in length")
    if not keypoints.shape[0]:
        return b""
    records = np.empty(keypoints.shape[0], KEYPOINT_DTYPE)
    step = _quantise_geometry(keypoints, records)
    _put_words(records, words)
    return np.array([step], _HEADER).tobytes() + records.tobytes()


def _put_words(records: np.ndarray, words: np.ndarray) -> None:
    """Store `(N,)` word ids in the 24-bit word fields of `(N,)` `records`."""
    words = np.asarray(words, np.int64)
    if words.size and (words.min() < 0 or words.max() >= MAX_WORDS):
        raise ValueError(f"visual words must lie in [0, {MAX_WORDS})")
    records["word_low"] = words & 0xFFFF
    records["word_high"] = words >> 16


def _quantise_geometry(keypoints: np.ndarray, records: np.ndarray) -> np.float32:
    """Fill the `x, y, scale, angle` fields of `(N,)` `records` from `(N, 4)` geometry;
    → the position step of the blob's header."""
    geometry = np.asarray(keypoints, np.float64)
    if not np.isfinite(geometry).all():
        raise ValueError("keypoint geometry must be finite")
    # A keypoint refined to just outside the image (a fraction of a pixel) is kept at 0.
    step = np.float32(max(float(geometry[:, :2].max()), 1.0) / 65535.0)
    records["x"] = np.clip(np.rint(geometry[:, 0] / step), 0, 65535)
    records["y"] = np.clip(np.rint(geometry[:, 1] / step), 0, 65535)
    octaves = np.log2(np.maximum(geometry[:, 2], MIN_SCALE) / MIN_SCALE)
    records["scale"] = np.clip(np.rint(octaves * SCALE_STEPS_PER_OCTAVE), 0, 255)
    records["angle"] = (
        np.rint(np.mod(geometry[:, 3], 360.0) * (256.0 / 360.0)).astype(np.int64) % 256
    )
    return step


def unpack_keypoints(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `pack_keypoints`: `(N, 4) float32` geometry and `(N,) int32` words."""
    if not data:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.int32)
    step = float(np.frombuffer(data, _HEADER, count=1)[0])
    records = np.frombuffer(data, KEYPOINT_DTYPE, offset=_HEADER.itemsize)
    geometry = np.empty((records.size, 4), np.float32)
    geometry[:, 0] = records["x"] * step
    geometry[:, 1] = records["y"] * step
    geometry[:, 2] = MIN_SCALE * np.exp2(records["scale"] / SCALE_STEPS_PER_OCTAVE)
    geometry[:, 3] = records["angle"] * (360.0 / 256.0)
    words = records["word_low"].astype(np.int32) | (records["word_high"].astype(np.int32) << 16)
    return geometry, words


#: The 10-byte record of schema versions 3 and 4 (word as `int32`).
_VERSION_4_DTYPE = np.dtype(
    [("x", "<u2"), ("y", "<u2"), ("scale", "u1"), ("angle", "u1"), ("word", "<i4")]
)


def repack_version_4(data: bytes) -> bytes:
    """A blob of schema versions 3–4 (10-byte records, word `int32`) in the current layout;
    geometry codes are copied unchanged."""
    if not data:
        return b""
    old = np.frombuffer(data, _VERSION_4_DTYPE, offset=_HEADER.itemsize)
    records = np.empty(old.size, KEYPOINT_DTYPE)
    for name in ("x", "y", "scale", "angle"):
        records[name] = old[name]
    _put_words(records, old["word"])
    return data[: _HEADER.itemsize] + records.tobytes()


def repack_version_2(data: bytes) -> bytes:
    """A blob of schema version 2 (x, y float32; scale, angle float16; word int32) in the
    layout of versions 3–4 (10-byte records; `repack_version_4` takes it on)."""
    old = np.frombuffer(
        data,
        np.dtype([("x", "<f4"), ("y", "<f4"), ("scale", "<f2"), ("angle", "<f2"), ("word", "<i4")]),
    )
    if not old.size:
        return b""
    geometry = np.stack([old["x"], old["y"], old["scale"], old["angle"]], axis=1).astype(np.float32)
    records = np.empty(old.size, _VERSION_4_DTYPE)
    step = _quantise_geometry(geometry, records)
    records["word"] = old["word"]
    return np.array([step], _HEADER).tobytes() + records.tobytes()
