#!/usr/bin/env python3
"""How close the verified poses of a benchmark's homography pairs come to the ground truth,
and whether refining them brings them closer.

Each pair's query (its `dst`) is searched at the default settings with its inliers returned;
the hit of its `src` gives the estimate, scored by `corner_error` as `viewfinder eval` does.
The refinements start from that estimate:

- `lsq<T`: the verifier's own polishing (`geometry.refine_homography`: least squares on the
  matches within T px, 5 rounds at most, a round kept when it loses none of them) on the
  returned inliers, at a tolerance T tighter than the verifier's;
- `ecc-thumbnail`: ECC photometric alignment (Evangelidis & Psarakis, "Parametric image
  alignment using enhanced correlation coefficient maximization", TPAMI 2008;
  `cv2.findTransformECC`, a homography) of the stored thumbnail onto the query shrunk to the
  thumbnail's scale;
- `ecc-original`: the same from the database image's own file at full resolution, which an
  index does not keep: what the pixels themselves decide.

Each pair also gets the median residual (px) of its inliers under the ground truth and
under the estimate: inliers that the estimate fits much better than the ground truth does
mean the keypoints, not the fit, are off.

Usage:
    python benchmarks/pose_refinement.py WORKDIR BENCHMARK [--index LOCATION]
        [--thresholds 1.5,3]

WORKDIR holds the cached query features of `viewfinder eval` (and the index, unless
`--index`). Prints a Markdown table of the pairs that some method leaves at 5 px or more,
then one JSON line: per method, the share of pairs under 5 px and the mean corner error over
the pairs with an estimate, and the p50 time (ms) of each ECC alignment.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from viewfinder.service.evaluation.benchmark import load_benchmark
from viewfinder.service.evaluation.evaluate import query_features
from viewfinder.service.evaluation.metrics import corner_error
from viewfinder.service.search.geometry import refine_homography, reprojection_errors
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.visual_index import VisualIndex

#: ECC's stopping rule: 100 iterations, or a correlation change under 1e-6.
ECC_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6)


def ecc(
    template: np.ndarray,
    query: np.ndarray,
    query_from_db: np.ndarray,
    db_scale: float,
    q_scale: float,
) -> tuple[np.ndarray | None, float]:
    """ECC alignment of the grey `template` (the database image at `db_scale` of its pixels)
    onto the grey `query` (at `q_scale`), from `query_from_db` in original pixels. Returns the
    aligned `query_from_db` in original pixels (None when ECC fails) and its time in ms."""
    to_template, to_query = np.diag([db_scale, db_scale, 1.0]), np.diag([q_scale, q_scale, 1.0])
    warp = to_query @ query_from_db @ np.linalg.inv(to_template)
    warp = (warp / warp[2, 2]).astype(np.float32)
    start = time.perf_counter()
    try:
        _, warp = cv2.findTransformECC(
            template.astype(np.float32),
            query.astype(np.float32),
            warp,
            cv2.MOTION_HOMOGRAPHY,
            ECC_CRITERIA,
            None,
            3,
        )
    except cv2.error:  # no convergence
        return None, (time.perf_counter() - start) * 1e3
    elapsed = (time.perf_counter() - start) * 1e3
    return np.linalg.inv(to_query) @ warp.astype(np.float64) @ to_template, elapsed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workdir", type=Path)
    parser.add_argument("benchmark", type=Path)
    parser.add_argument("--index")
    parser.add_argument("--thresholds", default="1.5,3", help="lsq thresholds, px")
    args = parser.parse_args(argv)
    benchmark = load_benchmark(args.benchmark)
    if not benchmark.homographies:
        parser.error(f"{args.benchmark} has no homography pairs")
    thresholds = [float(t) for t in args.thresholds.split(",") if t]
    options = SearchOptions(return_matches=True)
    methods = ["verified", *(f"lsq<{t:g}" for t in thresholds), "ecc-thumbnail", "ecc-original"]
    errors: dict[str, list[float]] = {m: [] for m in methods}
    ecc_ms: dict[str, list[float]] = {"ecc-thumbnail": [], "ecc-original": []}
    rows = []
    with VisualIndex.open(args.index or args.workdir / "index.sqlite") as index:
        features = query_features(
            [benchmark], args.workdir, index.settings.indexing, 2, False, options.grey_side
        )
        for pair in benchmark.homographies:
            src, dst = benchmark.qualify(pair.src), benchmark.qualify(pair.dst)
            result = index.search_features(features[dst][0], options)
            hit = next((h for h in result.hits if h.image_id == src and h.verified_by), None)
            with Image.open(benchmark.image_path(pair.src)) as im:
                width, height = im.size
            estimate = None if hit is None else hit.query_from_db
            found = {m: estimate for m in methods}
            residuals = (None, None)
            if hit is not None and hit.matches is not None and len(hit.matches) >= 8:
                pairs = np.asarray(hit.matches, np.float64)
                for t in thresholds:
                    found[f"lsq<{t:g}"], _ = refine_homography(
                        pairs[:, :2], pairs[:, 2:], estimate, t, (width, height), 5
                    )
                residuals = tuple(
                    round(float(np.median(reprojection_errors(h, pairs[:, :2], pairs[:, 2:]))), 2)
                    for h in (np.asarray(pair.H), estimate)
                )
                query = cv2.imread(str(benchmark.image_path(pair.dst)), cv2.IMREAD_GRAYSCALE)
                thumbnail = index.thumbnail(src)
                if thumbnail is not None:
                    small = cv2.imdecode(np.frombuffer(thumbnail, np.uint8), cv2.IMREAD_GRAYSCALE)
                    scale = small.shape[1] / width
                    shrunk = cv2.resize(
                        query, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA
                    )
                    found["ecc-thumbnail"], ms = ecc(small, shrunk, estimate, scale, scale)
                    ecc_ms["ecc-thumbnail"].append(ms)
                original = cv2.imread(str(benchmark.image_path(pair.src)), cv2.IMREAD_GRAYSCALE)
                found["ecc-original"], ms = ecc(original, query, estimate, 1.0, 1.0)
                ecc_ms["ecc-original"].append(ms)
            row = {m: corner_error(found[m], pair.H, width, height) for m in methods}
            for m in methods:
                errors[m].append(row[m])
            if any(not e < 5 for e in row.values()):
                rows.append((pair.src, pair.dst, row, residuals))
    print("| pair | " + " | ".join(methods) + " | inlier residual, truth / estimate |")
    print("|---" * (len(methods) + 2) + "|")
    for src, dst, row, (truth, fit) in rows:
        cells = " | ".join("—" if not np.isfinite(row[m]) else f"{row[m]:.2f}" for m in methods)
        print(f"| {src} → {dst} | {cells} | {truth if truth is not None else '—'} / {fit or '—'} |")
    summary = {}
    for m, values in errors.items():
        v = np.asarray(values)
        estimated = v[np.isfinite(v)]
        summary[m] = {
            "within_5px": round(float((v < 5).mean()), 4),
            "mean_px": round(float(estimated.mean()), 3) if estimated.size else None,
        }
    timing = {m: round(float(np.median(t)), 1) if t else None for m, t in ecc_ms.items()}
    print(
        json.dumps({"pairs": len(benchmark.homographies), "methods": summary, "ecc_p50_ms": timing})
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
