"""Compact descriptor codes: a PCA projection of (Root)SIFT quantised to signed bytes.

A visual word says only which cell of the vocabulary a descriptor fell into; two views of
one point often land in neighbouring leaves of a fine vocabulary and then never match.
Keeping a short code per feature lets verification match descriptors by nearest
neighbour, as Lowe (IJCV 2004, §7.1) does, inside a coarse cell of the tree instead of
inside one leaf. The code is the descriptor's first ``dims`` principal components (PCA on
SIFT: Ke & Sukthankar, CVPR 2004; on RootSIFT: Arandjelović & Zisserman, CVPR 2012),
scaled and rounded to ``int8``, so a code costs ``dims`` bytes per feature.

Trained with scikit-learn's `PCA` on the vocabulary's training sample.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

#: Version of :meth:`DescriptorCode.to_bytes`'s format.
DESCRIPTOR_CODE_FORMAT_VERSION = 1


@dataclass(frozen=True)
class DescriptorCodeOptions:
    """Options of :func:`train_descriptor_code`."""

    dims: int = 32  # principal components kept = bytes per feature
    # Share of training projections that fit in ±127 without clipping; the rest saturate.
    coverage: float = 0.999
    seed: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.dims <= 128:
            raise ValueError(f"dims must be in 1..128, got {self.dims}")
        if not 0.5 < self.coverage <= 1.0:
            raise ValueError(f"coverage must be in (0.5, 1], got {self.coverage}")


@dataclass(frozen=True)
class DescriptorCode:
    """``code(x) = clip(round((x - mean) @ components.T * scale), -127, 127)``.

    ``mean`` is ``(D,) float32``, ``components`` ``(dims, D) float32`` (orthonormal rows),
    ``scale`` code units per descriptor unit. Squared distances between codes approximate
    ``scale²`` times squared distances between the descriptors' projections.
    """

    mean: np.ndarray
    components: np.ndarray
    scale: float

    @property
    def dims(self) -> int:
        return int(self.components.shape[0])

    def encode(self, descriptors: np.ndarray, chunk: int = 65536) -> np.ndarray:
        """``(N, D)`` descriptors → ``(N, dims) int8`` codes."""
        descriptors = np.asarray(descriptors, np.float32)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.mean.shape[0]:
            raise ValueError(f"expected (N, {self.mean.shape[0]}) descriptors, got {descriptors.shape}")
        out = np.empty((descriptors.shape[0], self.dims), np.int8)
        for start in range(0, descriptors.shape[0], chunk):
            y = (descriptors[start:start + chunk] - self.mean) @ self.components.T
            out[start:start + chunk] = np.clip(np.rint(y * self.scale), -127, 127)
        return out

    def to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        np.savez(buffer, version=np.int64(DESCRIPTOR_CODE_FORMAT_VERSION), mean=self.mean,
                 components=self.components, scale=np.float64(self.scale))
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> "DescriptorCode":
        with np.load(io.BytesIO(data)) as z:
            version = int(z["version"])
            if version != DESCRIPTOR_CODE_FORMAT_VERSION:
                raise ValueError(f"unsupported descriptor code format {version}")
            return cls(z["mean"].astype(np.float32), z["components"].astype(np.float32),
                       float(z["scale"]))


def train_descriptor_code(descriptors: np.ndarray,
                          options: DescriptorCodeOptions = DescriptorCodeOptions()) -> DescriptorCode:
    """Fit the projection on ``(N, D)`` training descriptors (``N >= dims``)."""
    from sklearn.decomposition import PCA  # imported here: scikit-learn costs seconds to import

    descriptors = np.asarray(descriptors, np.float32)
    if descriptors.ndim != 2 or descriptors.shape[0] < options.dims or descriptors.shape[1] < options.dims:
        raise ValueError(f"need at least {options.dims} descriptors of at least {options.dims} "
                         f"dimensions to train a descriptor code, got {descriptors.shape}")
    pca = PCA(n_components=options.dims, random_state=options.seed).fit(descriptors)
    projected = np.abs(pca.transform(descriptors))
    extent = float(np.quantile(projected, options.coverage)) or 1.0
    return DescriptorCode(pca.mean_.astype(np.float32), pca.components_.astype(np.float32),
                          127.0 / extent)
