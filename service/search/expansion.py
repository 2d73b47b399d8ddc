"""Query expansion from spatially verified hits (Chum, Philbin, Sivic, Isard & Zisserman,
"Total Recall", ICCV 2007, §3).

A verified hit shows the query's object, often from another viewpoint or with detail the
query lacks. Average query expansion adds the visual words of the best verified hits to the
query and ranks the collection again. With Hamming embedding the added features vote with
their own signatures, read back from the hits' postings (see
`viewfinder.service.search.query_terms.signatures_in_postings`), so summing their votes
with the query's is the average of the bag-of-words vectors up to normalisation. Only a
hit's features that its transform maps inside the part of the query searched (its region,
or the whole photo) are added (the spatial constraint of Chum et al., §3: the rest of the
database image is not what the query showed).

Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viewfinder.service.search.geometry import project_points
from viewfinder.service.search.region import Roi


@dataclass(frozen=True)
class ExpansionOptions:
    """Settings of `expand` (average query expansion)."""

    hits: int = 10  # the best verified hits (by inliers) whose features join the query
    # A hit's feature joins when its transform maps it inside the part of the query searched,
    # grown by this fraction of that part's size on every side.
    margin: float = 0.0

    def __post_init__(self) -> None:
        if self.hits < 1:
            raise ValueError(f"expansion hits must be at least 1, got {self.hits}")
        if self.margin < 0:
            raise ValueError(f"expansion margin must be non-negative, got {self.margin}")


def features_in_view(
    db_keypoints: np.ndarray, query_from_db: np.ndarray, view: Roi, margin: float = 0.0
) -> np.ndarray:
    """Indices `(K,) int64` of the database features whose position (`db_keypoints[:, :2]`,
    `(M, ≥2)` database pixels) `query_from_db` `(3, 3)` maps inside `view`, the part of
    the query searched (`(x0, y0, x1, y1)` query pixels: the region, or the whole photo),
    grown by `margin` times its size on each side."""
    if not len(db_keypoints):
        return np.zeros(0, np.int64)
    x0, y0, x1, y1 = view
    xy = project_points(query_from_db, np.asarray(db_keypoints)[:, :2])
    dx, dy = margin * (x1 - x0), margin * (y1 - y0)
    with np.errstate(invalid="ignore"):
        inside = (
            (xy[:, 0] >= x0 - dx)
            & (xy[:, 0] < x1 + dx)
            & (xy[:, 1] >= y0 - dy)
            & (xy[:, 1] < y1 + dy)
        )
    return np.flatnonzero(inside)


def expansion_hits(num_inliers: np.ndarray, min_inliers: int, count: int) -> np.ndarray:
    """Indices `(≤ count,) int64` of the `count` candidates with the most inliers among
    those with at least `min_inliers` of `num_inliers` `(K,)`, ties in candidate order."""
    verified = np.flatnonzero(np.asarray(num_inliers) >= min_inliers)
    order = verified[np.lexsort((verified, -np.asarray(num_inliers)[verified]))]
    return order[:count]
