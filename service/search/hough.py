"""Spatial verification by pose clustering: Lowe's generalized Hough transform.

Follows Lowe, "Distinctive image features from scale-invariant keypoints", IJCV 2004, §7.
A single SIFT correspondence fixes a similarity pose of the database image in the query:
rotation `θ = angle_q − angle_d`, scale `s = size_q / size_d` and the position `c_q`
where the database image centre `c_d` lands,

    c_q = x_q + s R(θ) (c_d − x_d)                                          (§7.1)

Every match votes for its pose in a 4-D histogram over (x, y, log₂ s, θ) with Lowe's bins
(30° in orientation, a factor of 2 in scale, and 0.25 times the database image's larger
dimension, scaled by the bin's scale, in location), into the 2 closest bins of each
dimension: 16 votes per match. Each of the fullest bins is then verified by an iterative
least-squares affine fit (§7.4, eq. 5): members further than half a location bin from the
fit are discarded, the tolerance shrinks to `threshold_px`, and a final top-down pass
gathers every tentative match that agrees with the model. The peak whose model has the
most inliers wins; `viewfinder.service.search.geometry.refine_homography` can then make
it projective, which viewpoint changes such as Oxford 'graf' and 'wall' need.

Keypoint and transform conventions are those of `viewfinder.service.search.geometry`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from viewfinder.service.search import hamming_kernel
from viewfinder.service.search.geometry import Verification, is_plausible, refine_homography

# Votes per match: 2 closest bins in each of the 4 pose dimensions.
VOTES_PER_MATCH = 16


@dataclass(frozen=True)
class HoughOptions:
    """Options of `verify_hough`; bin sizes after Lowe (IJCV 2004, §7.3)."""

    # Orientation bin width (360 / n for an integer n is used); degrees.
    angle_bin_deg: float = 30.0
    # Scale bin width; octaves (log₂ of the scale ratio, 1 = a factor of 2).
    scale_bin_log2: float = 1.0
    # Location bin width as a fraction of the db image's larger side times the bin's
    # scale; 1.
    location_bin_fraction: float = 0.25
    # Matches predicting a scale change beyond this factor (up or down) do not vote; ratio.
    max_scale_ratio: float = 64.0
    # Fewest votes for a bin to be verified; matches (Lowe: 3).
    min_votes: int = 3
    # Most bins verified, fullest first; bins.
    max_peaks: int = 5
    # Inlier reprojection error of the final model; query detection pixels (see
    # `verify_matches`: the same tolerance whatever the upload's resolution).
    threshold_px: float = 6.0
    # Most least-squares / outlier-removal rounds per bin; rounds.
    max_fit_iterations: int = 12
    # Polish the best affine model into a least-squares homography on its inliers.
    refine_homography: bool = True
    # Most least-squares rounds of the polishing step; rounds.
    refine_iterations: int = 5


@dataclass(frozen=True)
class _Votes:
    """Hough votes of the valid matches: vote `v` was cast by match
    `match_index[v // 16]` for its scale choice `(v // 8) % 2`."""

    # (V,) int64 bin of each vote, compacted to 0 .. B-1.
    bins: np.ndarray
    # (B,) votes in each bin.
    bin_counts: np.ndarray
    # (K',) index into the tentative matches of each voting match.
    match_index: np.ndarray
    # (K', 2) location bin width for each voting match's 2 scale bins; query pixels.
    width_px: np.ndarray


# Packed key ranges up to this many bins are counted densely with np.bincount, which
# avoids sorting the votes; wider ranges (poses spread over many scales) are compacted
# with np.unique first. The limit is about where the two cost the same: beyond it, the
# array of counts costs more to allocate and scan than the votes cost to sort.
_MAX_DENSE_BINS = 1 << 18


def _closest_two(u: np.ndarray) -> np.ndarray:
    """Indices of the 2 unit bins whose centres (`k + 0.5`) are closest to `u`:
    `(...,)` float → `(..., 2) int64`."""
    low = np.floor(u - 0.5).astype(np.int64)
    return np.stack([low, low + 1], axis=-1)


def _voting(
    query_kp: np.ndarray, db_kp: np.ndarray, options: HoughOptions
) -> tuple[np.ndarray, np.ndarray]:
    """The matches that vote, `(K',)` indices into the `(K, 4) float64` keypoint rows,
    and their scales `size_q / size_d` `(K',)`: finite keypoints of positive size whose
    scale is within `options.max_scale_ratio` either way."""
    valid = (
        np.all(np.isfinite(query_kp), axis=1)
        & np.all(np.isfinite(db_kp), axis=1)
        & (query_kp[:, 2] > 0)
        & (db_kp[:, 2] > 0)
    )
    scale = np.ones(len(query_kp))
    scale[valid] = query_kp[valid, 2] / db_kp[valid, 2]
    valid &= (scale <= options.max_scale_ratio) & (scale >= 1.0 / options.max_scale_ratio)
    index = np.flatnonzero(valid)
    return index, scale[index]


def _angle_bins(options: HoughOptions) -> int:
    return max(1, int(round(360.0 / options.angle_bin_deg)))


def _pose_bins(
    q: np.ndarray,
    d: np.ndarray,
    s: np.ndarray,
    width: np.ndarray,
    height: np.ndarray,
    longest: np.ndarray,
    options: HoughOptions,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The 2 closest bins of each pose dimension of `(K,)` voting matches: `q` and `d`
    `(K, 4) float64` their query and database keypoints, `s` `(K,)` their scales, `width`,
    `height` and `longest` `(K,)` the size of each one's database image in pixels. Returns
    the scale `(K, 2)`, angle `(K, 2)`, x and y `(K, 2 scale, 2)` bins and the location
    bin width `(K, 2)` of each scale bin, in query pixels."""
    rotation_deg = np.mod(q[:, 3] - d[:, 3], 360.0)
    theta = np.radians(rotation_deg)
    cos, sin = np.cos(theta), np.sin(theta)
    to_centre_x = 0.5 * width - d[:, 0]
    to_centre_y = 0.5 * height - d[:, 1]
    centre_x = q[:, 0] + s * (cos * to_centre_x - sin * to_centre_y)
    centre_y = q[:, 1] + s * (sin * to_centre_x + cos * to_centre_y)

    num_angle_bins = _angle_bins(options)
    scale_bins = _closest_two(np.log2(s) / options.scale_bin_log2)  # (K, 2)
    angle_bins = np.mod(_closest_two(rotation_deg * num_angle_bins / 360.0), num_angle_bins)
    # The location bin grows with the pose scale (Lowe: "the maximum projected training
    # image dimension, using the predicted scale"); each scale bin uses its centre scale.
    width_px = (options.location_bin_fraction * longest)[:, None] * np.exp2(
        (scale_bins + 0.5) * options.scale_bin_log2
    )  # (K, 2)
    x_bins = _closest_two(centre_x[:, None] / width_px)  # (K, 2 scale, 2 x)
    y_bins = _closest_two(centre_y[:, None] / width_px)  # (K, 2 scale, 2 y)
    return scale_bins, angle_bins, x_bins, y_bins, width_px


def _bin_keys(
    scale_bins: np.ndarray,
    angle_bins: np.ndarray,
    x_bins: np.ndarray,
    y_bins: np.ndarray,
    num_angle_bins: int,
    num_x: int | np.ndarray,
    num_y: int | np.ndarray,
) -> np.ndarray:
    """The 16 bins of each of `K` matches (`_pose_bins`' bins, each counted from 0), each
    packed into one int64 key laid out (scale, angle, x, y): `(K, 2, 2, 2, 2)`. `num_x` and
    `num_y` are the x and y extents, one for all or `(K,)` one per match."""
    shape = (-1, 1, 1, 1, 1)
    num_x, num_y = np.reshape(num_x, shape), np.reshape(num_y, shape)
    return (
        (scale_bins[:, :, None, None, None] * num_angle_bins + angle_bins[:, None, :, None, None])
        * (num_x * num_y)
        + x_bins[:, :, None, :, None] * num_y
        + y_bins[:, :, None, None, :]
    )


def _vote(
    query_kp: np.ndarray, db_kp: np.ndarray, db_size: tuple[float, float], options: HoughOptions
) -> _Votes:
    """Cast 16 pose votes per match and count them per bin (no loop over matches).

    `query_kp` and `db_kp` `(K, 4) float64` are the keypoints of the matches, row for row;
    `db_size` is the database image's `(width, height)` in pixels; `options` holds the bin
    sizes.
    """
    index, s = _voting(query_kp, db_kp, options)
    if index.size == 0:
        empty = np.empty(0, dtype=np.int64)
        return _Votes(empty, empty, empty, np.empty((0, 2)))
    q, d = np.take(query_kp, index, axis=0), np.take(db_kp, index, axis=0)
    sides = np.repeat(
        np.array([[db_size[0]], [db_size[1]], [max(db_size)]], np.float64), index.size, 1
    )
    scale_bins, angle_bins, x_bins, y_bins, width_px = _pose_bins(q, d, s, *sides, options)
    num_angle_bins = _angle_bins(options)

    # Vote v belongs to match v // 16; the scale limit keeps the ranges small.
    scale_bins -= scale_bins.min()
    x_bins -= x_bins.min()
    y_bins -= y_bins.min()
    num_x, num_y = int(x_bins.max()) + 1, int(y_bins.max()) + 1
    keys = _bin_keys(scale_bins, angle_bins, x_bins, y_bins, num_angle_bins, num_x, num_y).ravel()
    num_bins = (int(scale_bins.max()) + 1) * num_angle_bins * num_x * num_y
    if num_bins > _MAX_DENSE_BINS:
        _, keys = np.unique(keys, return_inverse=True)
        keys = keys.ravel()
    return _Votes(bins=keys, bin_counts=np.bincount(keys), match_index=index, width_px=width_px)


def pose_peak(
    query_keypoints: np.ndarray,
    db_keypoints: np.ndarray,
    matches: np.ndarray,
    db_size: tuple[float, float],
    options: HoughOptions = HoughOptions(),
) -> np.ndarray:
    """The tentative matches in the fullest bin of the 4-D pose histogram of
    `verify_hough` (16 votes per match, at most one per bin): the most matches that
    agree on one similarity pose within a bin's widths. Their number is a cheap bound to
    reject hopeless candidates before robust fitting (random matches spread their votes
    over thousands of bins), and they are a consistent group to seed a fit with.

    `query_keypoints` `(N, 4)` and `db_keypoints` `(M, 4)` are `[x, y, size, angle_deg]`
    rows; `matches` `(K, 2)` integer holds the tentative `(query_index, db_index)` pairs;
    `db_size` is the database image's `(width, height)` in pixels; `options` holds the bin
    widths and the scale-ratio limit. Returns `(P,) int64` sorted indices into `matches`;
    empty when none votes.
    """
    return batched_pose_peaks(query_keypoints, [(db_keypoints, matches, db_size)], options)[0]


def batched_pose_peaks(
    query_keypoints: np.ndarray,
    candidates: Sequence[tuple[np.ndarray, np.ndarray, tuple[float, float]]],
    options: HoughOptions = HoughOptions(),
) -> list[np.ndarray]:
    """`pose_peak` of many database images at once: `candidates` holds, per image, its
    `(db_keypoints (M, 4), matches (K, 2), db_size)`. Returns what `pose_peak` returns for
    each, by the same floating operations on the concatenated matches (each vote's bins
    depend on its own match and image only); the bins of one image keep their order, so
    that ties between its fullest bins fall as in `pose_peak`. One pass of numpy calls
    instead of one per image (the cost of a few dozen matches is mostly the calls'), then
    each image's fullest bin counted by a compiled loop (`_fullest`; by numpy reductions,
    `_fullest_numpy`, without numba)."""
    out = [np.zeros(0, np.int64) for _ in candidates]
    matches = [np.asarray(m).reshape(-1, 2) for _, m, _ in candidates]
    sizes = np.array([len(m) for m in matches], np.int64)
    if not sizes.sum():
        return out
    # Rows gathered as stored (`np.take`: whole rows, unlike indexing), then widened: the
    # same float64 values as widening first.
    q = np.take(query_keypoints, np.concatenate(matches)[:, 0], axis=0).astype(np.float64)
    d = np.concatenate(
        [np.take(kp, m[:, 1], axis=0) for (kp, _, _), m in zip(candidates, matches, strict=True)]
    ).astype(np.float64)
    owner = np.repeat(np.arange(len(candidates)), sizes)
    local = np.arange(owner.size) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    index, s = _voting(q, d, options)
    if index.size == 0:
        return out
    q, d = np.take(q, index, axis=0), np.take(d, index, axis=0)
    owner, local = owner[index], local[index]
    sides = np.array([(size[0], size[1], max(size)) for _, _, size in candidates], np.float64)
    scale_bins, angle_bins, x_bins, y_bins, _ = _pose_bins(q, d, s, *sides[owner].T, options)
    num_angle_bins = _angle_bins(options)
    groups = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    if hamming_kernel.enabled():
        bounds = np.r_[groups, owner.size]
        found = _fullest(scale_bins, angle_bins, x_bins, y_bins, bounds, num_angle_bins)
        in_peak = np.flatnonzero(found)
    else:
        in_peak = _fullest_numpy(scale_bins, angle_bins, x_bins, y_bins, groups, num_angle_bins)
    found = owner[in_peak]
    bounds = np.searchsorted(found, np.arange(len(candidates) + 1))
    for j in range(len(candidates)):
        if bounds[j + 1] > bounds[j]:
            out[j] = local[in_peak[bounds[j] : bounds[j + 1]]].astype(np.int64)
    return out


def _fullest_numpy(
    scale_bins: np.ndarray,
    angle_bins: np.ndarray,
    x_bins: np.ndarray,
    y_bins: np.ndarray,
    groups: np.ndarray,
    num_angle_bins: int,
) -> np.ndarray:
    """The votes in their image's fullest bin (the first of equals in key order): `(V',)`
    sorted indices into the `(V,)` votes of `_pose_bins`, whose images' runs start at
    `groups` `(G,)`."""
    owner_size = len(scale_bins)
    # Each image's bins from its own minima, packed as `_vote` packs them, then offset by
    # the bins of the images before it.
    per_vote = np.diff(np.r_[groups, owner_size])

    def lowest(bins: np.ndarray) -> np.ndarray:
        flat = bins.reshape(len(bins), -1)
        return np.repeat(np.minimum.reduceat(flat.min(axis=1), groups), per_vote)

    def extent(bins: np.ndarray) -> np.ndarray:
        flat = bins.reshape(len(bins), -1)
        return np.maximum.reduceat(flat.max(axis=1), groups) + 1

    scale_bins = scale_bins - lowest(scale_bins)[:, None]
    x_bins = x_bins - lowest(x_bins)[:, None, None]
    y_bins = y_bins - lowest(y_bins)[:, None, None]
    num_x, num_y = extent(x_bins), extent(y_bins)
    num_bins = extent(scale_bins) * num_angle_bins * num_x * num_y
    offset = np.cumsum(num_bins) - num_bins
    nx, ny, base = (np.repeat(v, per_vote) for v in (num_x, num_y, offset))
    keys = base[:, None] + _bin_keys(
        scale_bins, angle_bins, x_bins, y_bins, num_angle_bins, nx, ny
    ).reshape(owner_size, -1)
    ordered = np.sort(keys, axis=None)
    first_of_key = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]])
    unique, counts = ordered[first_of_key], np.diff(np.r_[first_of_key, ordered.size])
    # The fullest bin of each image (the first of equals): its bins are a contiguous run of
    # `unique`, in order.
    group_of_bin = np.searchsorted(offset, unique, side="right") - 1
    starts = np.flatnonzero(np.r_[True, group_of_bin[1:] != group_of_bin[:-1]])
    most = np.repeat(np.maximum.reduceat(counts, starts), np.diff(np.r_[starts, unique.size]))
    peaks = np.flatnonzero(counts == most)
    peaks = peaks[np.r_[True, group_of_bin[peaks[1:]] != group_of_bin[peaks[:-1]]]]
    vote_group = np.repeat(np.arange(groups.size), per_vote)
    return np.flatnonzero(np.any(keys == unique[peaks][vote_group][:, None], axis=1))


#: 2⁶⁴ / φ as a signed 64-bit integer: Fibonacci hashing (Knuth, TAOCP vol. 3, §6.4).
_FIBONACCI = np.int64(-7046029254386353131)


@hamming_kernel.jit
def _fullest(scale_bins, angle_bins, x_bins, y_bins, bounds, num_angle_bins):  # pragma: no cover
    """`_fullest_numpy` compiled, image by image (`bounds` `(G + 1,)`: the first vote of
    each and the end), as a `(V,) bool` mask: the same keys, counted in a hash table
    (open addressing) instead of sorted, the fullest kept as it fills (the lowest key of
    those that reach the highest count, as the first of equals in key order)."""
    votes = scale_bins.shape[0]
    in_peak = np.zeros(votes, np.bool_)
    most_votes = 1
    for g in range(bounds.size - 1):
        most_votes = max(most_votes, bounds[g + 1] - bounds[g])
    size = 1
    while size < 32 * most_votes:  # at most half full
        size *= 2
    table, counts = np.full(size, -1, np.int64), np.zeros(size, np.int64)
    keys, slots = np.empty(16 * most_votes, np.int64), np.empty(16 * most_votes, np.int64)
    for g in range(bounds.size - 1):
        first, end = bounds[g], bounds[g + 1]
        low_s, low_x, low_y = scale_bins[first, 0], x_bins[first, 0, 0], y_bins[first, 0, 0]
        high_x, high_y = low_x, low_y
        for v in range(first, end):
            for i in range(2):
                low_s = min(low_s, scale_bins[v, i])
                for j in range(2):
                    low_x, high_x = min(low_x, x_bins[v, i, j]), max(high_x, x_bins[v, i, j])
                    low_y, high_y = min(low_y, y_bins[v, i, j]), max(high_y, y_bins[v, i, j])
        num_y = high_y - low_y + 1
        num_xy = (high_x - low_x + 1) * num_y
        mask = size - 1
        while mask > 1 and mask + 1 >= 64 * (end - first):  # a table for this image's votes
            mask >>= 1
        n, peak, most = 0, np.int64(-1), 0
        for v in range(first, end):
            for i in range(2):
                for a in range(2):
                    head = ((scale_bins[v, i] - low_s) * num_angle_bins + angle_bins[v, a]) * num_xy
                    for j in range(2):
                        for k in range(2):
                            key = head + (x_bins[v, i, j] - low_x) * num_y + y_bins[v, i, k] - low_y
                            slot = (key * _FIBONACCI) >> 40 & mask
                            while table[slot] != key and table[slot] != -1:
                                slot = (slot + 1) & mask
                            keys[n], slots[n], table[slot] = key, slot, key
                            n += 1
                            counts[slot] += 1
                            c = counts[slot]
                            if c > most or (c == most and key < peak):
                                peak, most = key, c
        for r in range(n):  # the table emptied for the next image, and the peak's votes
            table[slots[r]], counts[slots[r]] = -1, 0
            in_peak[first + r // 16] |= keys[r] == peak
    return in_peak


def _peaks(bin_counts: np.ndarray, options: HoughOptions) -> np.ndarray:
    """The `max_peaks` fullest bins with at least `min_votes` votes, fullest first."""
    candidates = np.flatnonzero(bin_counts >= options.min_votes)
    if candidates.size > options.max_peaks:
        top = np.argpartition(-bin_counts[candidates], options.max_peaks - 1)
        candidates = np.sort(candidates[top[: options.max_peaks]])
    return candidates[np.argsort(-bin_counts[candidates], kind="stable")]


def _fit_affine(db_xy: np.ndarray, query_xy: np.ndarray) -> np.ndarray | None:
    """Least-squares affine map from database to query points (Lowe 2004, eq. 5).

    Solved on centred coordinates through the 2×2 normal equations, which is exact for the
    6-parameter affine model and well conditioned.

    `db_xy`, `query_xy` `(K, 2) float64` corresponding points, `K >= 3` → `(3, 3) float64`
    affine `query_from_db`, or None when the points are collinear.
    """
    db_mean = db_xy.sum(axis=0) / len(db_xy)
    query_mean = query_xy.sum(axis=0) / len(query_xy)
    db_c = db_xy - db_mean
    normal = db_c.T @ db_c  # 2×2
    det = normal[0, 0] * normal[1, 1] - normal[0, 1] * normal[1, 0]
    if not det > 1e-9 * (normal[0, 0] + normal[1, 1]) ** 2:
        return None
    inverse = np.array([[normal[1, 1], -normal[0, 1]], [-normal[1, 0], normal[0, 0]]]) / det
    linear = (inverse @ (db_c.T @ (query_xy - query_mean))).T
    model = np.eye(3)
    model[:2, :2] = linear
    model[:2, 2] = query_mean - linear @ db_mean
    return model


def _affine_errors(model: np.ndarray, query_xy: np.ndarray, db_xy: np.ndarray) -> np.ndarray:
    """`(K,)` Euclidean residuals of an affine `model` in query pixels."""
    diff = db_xy @ model[:2, :2].T + model[:2, 2] - query_xy
    return np.hypot(diff[:, 0], diff[:, 1])


def _fit_peak(
    members: np.ndarray,
    start_tolerance_px: float,
    query_xy: np.ndarray,
    db_xy: np.ndarray,
    options: HoughOptions,
) -> np.ndarray | None:
    """Iterative least-squares affine fit of one Hough bin (Lowe 2004, §7.4).

    The bin's members are fitted and those further than the tolerance from the fit are
    discarded; the tolerance starts at half the bin's location width and halves each round
    down to `threshold_px`. Then top-down rounds let every tentative match within
    `threshold_px` of the model join, until the inlier set is stable.

    `members` `(P,) int` indexes the matches that voted for the bin; `start_tolerance_px` is
    the first outlier tolerance (half the bin's location width) in pixels; `query_xy` and
    `db_xy` `(K, 2) float64` are the points of all tentative matches; `options` holds the
    threshold and the iteration budget. Returns the `(3, 3)` affine model, or None when
    fewer than 3 consistent matches remain.
    """
    tolerance = max(start_tolerance_px, options.threshold_px)
    model = None
    top_down = False
    for _ in range(options.max_fit_iterations):
        if members.size < 3:
            break
        fitted = _fit_affine(db_xy[members], query_xy[members])
        if fitted is None:
            break
        model = fitted
        if not top_down:
            errors = _affine_errors(model, query_xy[members], db_xy[members])
            members = members[errors < tolerance]
            top_down = tolerance <= options.threshold_px
            tolerance = max(options.threshold_px, 0.5 * tolerance)
        else:
            updated = np.flatnonzero(_affine_errors(model, query_xy, db_xy) < options.threshold_px)
            if np.array_equal(updated, members):
                break
            members = updated
    return model if members.size >= 3 else None


def verify_hough(
    query_keypoints: np.ndarray,
    db_keypoints: np.ndarray,
    matches: np.ndarray,
    db_size: tuple[float, float],
    options: HoughOptions = HoughOptions(),
    min_peak_votes: int = 0,
) -> Verification:
    """Verify tentative matches by Hough pose clustering and a least-squares fit.

    `query_keypoints` `(N, 4) float32` are `[x, y, size, angle_deg]` rows in query pixels,
    `db_keypoints` `(M, 4) float32` rows in the same layout in database pixels; `matches`
    `(K, 2)` integer holds the tentative `(query_index, db_index)` pairs; `db_size` is the
    database image's `(width, height)` in pixels; `options` holds the bin sizes, thresholds
    and iteration budgets. No bin is fitted when the fullest holds fewer votes than
    `min_peak_votes` (the prefilter of `pose_peak`, from the votes cast here); 0: no
    prefilter.

    Returns a `Verification` over the `K` matches; no model (zero inliers) when no bin has
    `min_votes` votes, the fullest has fewer than `min_peak_votes`, or no bin yields a
    plausible model.
    """
    matches = np.asarray(matches).reshape(-1, 2)
    num_matches = len(matches)
    if num_matches < 3:
        return Verification.none(num_matches)
    query_kp = np.take(query_keypoints, matches[:, 0], axis=0).astype(np.float64)
    db_kp = np.take(db_keypoints, matches[:, 1], axis=0).astype(np.float64)
    query_xy = np.ascontiguousarray(query_kp[:, :2])
    db_xy = np.ascontiguousarray(db_kp[:, :2])

    votes = _vote(query_kp, db_kp, db_size, options)
    if not votes.bin_counts.size or int(votes.bin_counts.max()) < min_peak_votes:
        return Verification.none(num_matches)
    best_model: np.ndarray | None = None
    best_inliers = np.zeros(num_matches, dtype=bool)
    for peak in _peaks(votes.bin_counts, options):
        in_bin = np.flatnonzero(votes.bins == peak)
        voter = in_bin // VOTES_PER_MATCH
        members = votes.match_index[voter]
        # Neighbouring bins share most votes of one pose; skip a bin the best model
        # already explains.
        if best_model is not None and 2 * int(best_inliers[members].sum()) >= members.size:
            continue
        width = votes.width_px[voter[0], (in_bin[0] // (VOTES_PER_MATCH // 2)) % 2]
        model = _fit_peak(members, 0.5 * width, query_xy, db_xy, options)
        if model is None or not is_plausible(model, db_size[0], db_size[1]):
            continue
        inliers = _affine_errors(model, query_xy, db_xy) < options.threshold_px
        if int(inliers.sum()) > int(best_inliers.sum()):
            best_model, best_inliers = model, inliers

    if best_model is None:
        return Verification.none(num_matches)
    if options.refine_homography:
        best_model, best_inliers = refine_homography(
            query_xy, db_xy, best_model, options.threshold_px, db_size, options.refine_iterations
        )
    return Verification(
        num_inliers=int(best_inliers.sum()), query_from_db=best_model, inliers=best_inliers
    )
