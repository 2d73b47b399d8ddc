"""Compact descriptor codes: a PCA projection of (Root)SIFT quantised to signed bytes.

A visual word says only which cell of the vocabulary a descriptor fell into; two views of
one point often land in neighbouring leaves of a fine vocabulary and then never match.
Keeping a short code per feature lets verification match descriptors by nearest
neighbour, as Lowe (IJCV 2004, §7.1) does, inside a coarse cell of the tree instead of
inside one leaf. The code is the descriptor's first `dims` principal components (PCA on
SIFT: Ke & Sukthankar, CVPR 2004; on RootSIFT: Arandjelović & Zisserman, CVPR 2012),
scaled and rounded to signed integers of `bits` bits:

- `bits = 8`: one scale for every component, values in ±127, `dims` bytes per feature;
- `bits = 4`: one scale per component (each component's own coverage quantile maps to
  ±7, since the later components have far less variance than the first), two components
  per byte, `dims / 2` bytes per feature.

`DescriptorCode.decode` gives back the projections (in descriptor units, up to one common
factor for 8-bit codes) that matching compares.

Trained with scikit-learn's `PCA` on the vocabulary's training sample.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from viewfinder.indexer import kernels

#: Version of `DescriptorCode.to_bytes`'s format (2: `bits` and per-component scales).
DESCRIPTOR_CODE_FORMAT_VERSION = 2
#: Widths a code component may have.
CODE_BITS = (4, 8)


@dataclass(frozen=True)
class DescriptorCodeOptions:
    """Options of `train_descriptor_code`."""

    dims: int = 32  # principal components kept
    bits: int = 4  # per component: 4 (dims / 2 bytes per feature) or 8 (dims bytes)
    # Share of training projections that fit the signed range without clipping; the rest
    # saturate (of all components at 8 bits, of each component at 4).
    coverage: float = 0.999
    seed: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.dims <= 128:
            raise ValueError(f"dims must be in 1..128, got {self.dims}")
        if self.bits not in CODE_BITS:
            raise ValueError(f"bits must be one of {CODE_BITS}, got {self.bits}")
        if self.bits == 4 and self.dims % 2:
            raise ValueError(f"4-bit codes need an even number of dims, got {self.dims}")
        if not 0.5 < self.coverage <= 1.0:
            raise ValueError(f"coverage must be in (0.5, 1], got {self.coverage}")


@dataclass(frozen=True)
class DescriptorCode:
    """`q(x) = clip(round((x - mean) @ components.T * scale), -m, m)` with `m = 2^(bits-1) - 1`.

    `mean` is `(D,) float32`, `components` `(dims, D) float32` (orthonormal rows),
    `scale` code units per descriptor unit: a number for 8-bit codes, `(dims,) float32`
    (one per component) for 4-bit ones. Stored codes are `(N, width) int8` bytes:
    `q` itself at 8 bits, two `q + 8` nibbles per byte (first component high) at 4.
    """

    mean: np.ndarray
    components: np.ndarray
    scale: float | np.ndarray
    bits: int = 8

    @property
    def dims(self) -> int:
        return int(self.components.shape[0])

    @property
    def width(self) -> int:
        """Bytes per feature."""
        return self.dims if self.bits == 8 else self.dims // 2

    def encode(self, descriptors: np.ndarray, chunk: int = 65536) -> np.ndarray:
        """`(N, D)` descriptors → `(N, width) int8` codes."""
        descriptors = np.asarray(descriptors, np.float32)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.mean.shape[0]:
            raise ValueError(
                f"expected (N, {self.mean.shape[0]}) descriptors, got {descriptors.shape}"
            )
        limit = (1 << (self.bits - 1)) - 1
        scale = np.asarray(self.scale, np.float32)
        out = np.empty((descriptors.shape[0], self.width), np.int8)
        for start in range(0, descriptors.shape[0], chunk):
            y = (descriptors[start : start + chunk] - self.mean) @ self.components.T
            q = np.clip(np.rint(y * scale), -limit, limit)
            if self.bits == 8:
                out[start : start + chunk] = q
            else:
                nibbles = (q + 8).astype(np.uint8)
                out[start : start + chunk] = ((nibbles[:, 0::2] << 4) | nibbles[:, 1::2]).view(
                    np.int8
                )
        return out

    def decode(self, codes: np.ndarray) -> np.ndarray:
        """`(N, width)` codes → `(N, dims) float32` projections for matching, a new array:
        at 8 bits the code values themselves (the common scale changes no nearest neighbour
        or distance ratio, and integer values keep the matching arithmetic exact), at 4 bits
        the values divided by each component's scale, decoded in one compiled pass
        (`kernels.enabled()`) through a table of each component's 16 values, which the
        numpy path's own float32 operations give: the same values, bit for bit."""
        codes = np.asarray(codes)
        if self.bits == 8:
            return codes.astype(np.float32)
        packed = codes.view(np.uint8).reshape(-1, self.width)
        if kernels.enabled():
            return _decode_nibbles(np.ascontiguousarray(packed), self._nibble_values)
        values = np.empty((packed.shape[0], self.dims), np.float32)
        values[:, 0::2] = (packed >> 4).astype(np.float32) - 8.0
        values[:, 1::2] = (packed & 15).astype(np.float32) - 8.0
        values /= np.asarray(self.scale, np.float32)
        return values

    @cached_property
    def _nibble_values(self) -> np.ndarray:
        """`(dims, 16) float32`: what `decode` makes of each nibble value in each component,
        by the same operations."""
        nibbles = np.arange(16, dtype=np.float32) - 8.0
        return np.ascontiguousarray(nibbles[None, :] / np.asarray(self.scale, np.float32)[:, None])

    def to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        np.savez(
            buffer,
            version=np.int64(DESCRIPTOR_CODE_FORMAT_VERSION),
            mean=self.mean,
            components=self.components,
            scale=np.asarray(self.scale, np.float64),
            bits=np.int64(self.bits),
        )
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> DescriptorCode:
        with np.load(io.BytesIO(data)) as z:
            version = int(z["version"])
            if version not in (1, DESCRIPTOR_CODE_FORMAT_VERSION):
                raise ValueError(f"unsupported descriptor code format {version}")
            bits = int(z["bits"]) if "bits" in z.files else 8
            scale = z["scale"]
            return cls(
                z["mean"].astype(np.float32),
                z["components"].astype(np.float32),
                float(scale) if scale.ndim == 0 else scale.astype(np.float32),
                bits,
            )


def train_descriptor_code(
    descriptors: np.ndarray, options: DescriptorCodeOptions = DescriptorCodeOptions()
) -> DescriptorCode:
    """Fit the projection on `(N, D)` training descriptors (`N >= dims`)."""
    from sklearn.decomposition import PCA  # imported here: scikit-learn costs seconds to import

    descriptors = np.asarray(descriptors, np.float32)
    if (
        descriptors.ndim != 2
        or descriptors.shape[0] < options.dims
        or descriptors.shape[1] < options.dims
    ):
        raise ValueError(
            f"need at least {options.dims} descriptors of at least {options.dims} "
            f"dimensions to train a descriptor code, got {descriptors.shape}"
        )
    pca = PCA(n_components=options.dims, random_state=options.seed).fit(descriptors)
    projected = np.abs(pca.transform(descriptors))
    mean, components = pca.mean_.astype(np.float32), pca.components_.astype(np.float32)
    if options.bits == 8:
        extent = float(np.quantile(projected, options.coverage)) or 1.0
        return DescriptorCode(mean, components, 127.0 / extent)
    extents = np.quantile(projected, options.coverage, axis=0)
    extents = np.where(extents > 0, extents, 1.0)
    return DescriptorCode(mean, components, (7.0 / extents).astype(np.float32), options.bits)


def _decode_nibbles_loop(packed: np.ndarray, table: np.ndarray) -> np.ndarray:
    """`(N, 2 w) float32`: each row of `packed` `(N, w) uint8`, each byte's high then low
    nibble looked up in its component's row of `table` `(2 w, 16) float32`."""
    rows, width = packed.shape
    out = np.empty((rows, 2 * width), np.float32)
    for i in range(rows):
        for j in range(width):
            byte = packed[i, j]
            out[i, 2 * j] = table[2 * j, byte >> 4]
            out[i, 2 * j + 1] = table[2 * j + 1, byte & 15]
    return out


_decode_nibbles = kernels.compiled(_decode_nibbles_loop)
