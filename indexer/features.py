"""Local features: SIFT keypoints and (Root)SIFT descriptors.

Keypoints are reported in the pixel coordinates of the original, EXIF-oriented image,
whatever shrinking was applied before extraction, so that transforms between images are
expressed in the pixels a user sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from viewfinder.indexer.decode import DecodedImage, DecodeOptions, decode_image

#: Columns of a keypoint array: x, y (px), scale (SIFT diameter, px), angle (degrees, 0–360).
KEYPOINT_COLUMNS = ("x", "y", "scale", "angle")


@dataclass(frozen=True)
class FeatureOptions:
    """SIFT extraction settings (Lowe, IJCV 2004)."""

    max_keypoints: int = 3000  # keep at most this many keypoints, strongest response first; 0 = all
    root_sift: bool = True  # Hellinger-normalised descriptors (Arandjelović & Zisserman, CVPR 2012)
    contrast_threshold: float = 0.04  # SIFT's DoG contrast threshold (OpenCV default)
    edge_threshold: float = 10.0  # SIFT's edge-response threshold (OpenCV default)
    decode: DecodeOptions = DecodeOptions()  # decoding and shrinking of the image


@dataclass(frozen=True)
class Features:
    """Keypoints and descriptors of one image.

    `keypoints` is `(N, 4) float32` with columns `KEYPOINT_COLUMNS`, in original pixels;
    `descriptors` is `(N, 128) float32`; `width`, `height` are the original image size in
    px; `scale` is detection pixels per original pixel (≤ 1: the image was shrunk to
    `DecodeOptions.max_side` before detection), so that tolerances can be stated in the
    pixels keypoints were detected in, whatever the upload's resolution.

    `grey`, when extraction was asked to keep it (`grey_side`), is the decoded grey image
    `(h, w) uint8` shrunk to at most that side: what the edges of a query are found in
    (`viewfinder.service.search.chamfer`); its pixels per original pixel are `grey_scale`.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    width: int
    height: int
    scale: float = 1.0
    grey: np.ndarray | None = None

    @property
    def grey_scale(self) -> float:
        """`grey` pixels per original pixel (1 without `grey`)."""
        return 1.0 if self.grey is None else self.grey.shape[1] / self.width

    @property
    def num_features(self) -> int:
        return int(self.keypoints.shape[0])

    def within(self, roi: tuple[float, float, float, float]) -> Features:
        """The features whose keypoint lies inside `roi = (x0, y0, x1, y1)` (original px)."""
        x0, y0, x1, y1 = roi
        x, y = self.keypoints[:, 0], self.keypoints[:, 1]
        keep = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        return Features(
            self.keypoints[keep],
            self.descriptors[keep],
            self.width,
            self.height,
            self.scale,
            self.grey,
        )


def root_sift(descriptors: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """RootSIFT: L1-normalise then take the element-wise square root.

    `(N, 128) float32 → (N, 128) float32` with unit L2 norm rows (Arandjelović &
    Zisserman, "Three things everyone should know", CVPR 2012, §3.1).
    """
    d = np.asarray(descriptors, dtype=np.float32)
    d = d / (np.abs(d).sum(axis=1, keepdims=True) + eps)
    return np.sqrt(d, dtype=np.float32)


def _sift(options: FeatureOptions) -> cv2.SIFT:
    return cv2.SIFT_create(
        nfeatures=options.max_keypoints,
        contrastThreshold=options.contrast_threshold,
        edgeThreshold=options.edge_threshold,
    )


def kept_grey(image: DecodedImage, side: int) -> np.ndarray | None:
    """`image.grey` shrunk (`cv2.INTER_AREA`) to at most `side` px on its longer side, a
    copy; None when `side` is 0."""
    if side <= 0:
        return None
    grey = image.grey
    longest = max(grey.shape)
    if longest <= side:
        return grey.copy()
    factor = side / longest
    size = (max(1, round(grey.shape[1] * factor)), max(1, round(grey.shape[0] * factor)))
    return cv2.resize(grey, size, interpolation=cv2.INTER_AREA)


def extract_from_grey(
    image: DecodedImage, options: FeatureOptions = FeatureOptions(), grey_side: int = 0
) -> Features:
    """Detect and describe SIFT features in a decoded image; with `grey_side`, the features
    keep the grey image shrunk to that side (`Features.grey`)."""
    grey = kept_grey(image, grey_side)
    keypoints, descriptors = _sift(options).detectAndCompute(image.grey, None)
    if descriptors is None or not keypoints:
        return Features(
            np.zeros((0, 4), np.float32),
            np.zeros((0, 128), np.float32),
            image.width,
            image.height,
            image.scale,
            grey,
        )
    if options.max_keypoints and len(keypoints) > options.max_keypoints:
        # OpenCV may return a few more than asked (ties, extra orientations).
        order = np.argsort([-kp.response for kp in keypoints], kind="stable")[
            : options.max_keypoints
        ]
        keypoints = [keypoints[i] for i in order]
        descriptors = descriptors[order]
    geometry = np.array([(kp.pt[0], kp.pt[1], kp.size, kp.angle) for kp in keypoints], np.float32)
    # Pixel centres: original = (shrunk + 0.5) / scale − 0.5.
    geometry[:, :2] = (geometry[:, :2] + 0.5) / image.scale - 0.5
    geometry[:, 2] /= image.scale
    descriptors = root_sift(descriptors) if options.root_sift else descriptors.astype(np.float32)
    return Features(geometry, descriptors, image.width, image.height, image.scale, grey)


def extract_features(
    data: bytes, options: FeatureOptions = FeatureOptions(), grey_side: int = 0
) -> Features:
    """Decode image bytes and extract their features (keeping the grey image shrunk to
    `grey_side` px, when given); raises `ImageDecodeError` on bad bytes."""
    return extract_from_grey(decode_image(data, options.decode), options, grey_side)
