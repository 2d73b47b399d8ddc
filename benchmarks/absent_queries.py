#!/usr/bin/env python3
"""What a search for an object the collection lacks costs: the verification time of photos
that match nothing in an index, with the fallback of an unsure ranking
(`PreverifyOptions.fallback`, the default) and without it.

Usage:
    python benchmarks/absent_queries.py INDEX [PHOTO ...] [--fallback N]

INDEX is an index location. The photos default to scikit-image's sample photos (none of
which is in a collection built from other photos); give others when the index holds
those. Prints one JSON line: per setting, the p50 and mean of `timing_ms["verify"]` and how
many searches found a verified hit (a search that finds one is no absent-object search).
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import numpy as np
import skimage.data
from PIL import Image

from viewfinder.service.search.preverify import PreverifyOptions
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.visual_index import VisualIndex

#: scikit-image's sample photos of objects and scenes (colour or grey).
SAMPLE_PHOTOS = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "camera",
    "coins",
    "immunohistochemistry",
    "hubble_deep_field",
    "page",
    "brick",
    "grass",
)


def _sample_photos() -> list[tuple[str, bytes]]:
    out = []
    for name in SAMPLE_PHOTOS:
        image = getattr(skimage.data, name)()
        image = image[0] if isinstance(image, tuple) else image
        buffer = io.BytesIO()
        Image.fromarray(np.asarray(image)).convert("RGB").save(buffer, "JPEG", quality=90)
        out.append((name, buffer.getvalue()))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("index")
    parser.add_argument("photos", type=Path, nargs="*")
    parser.add_argument(
        "--fallback", type=int, default=PreverifyOptions().fallback, help="the fallback measured"
    )
    args = parser.parse_args(argv)
    photos = [(p.name, p.read_bytes()) for p in args.photos] or _sample_photos()
    settings = {
        f"fallback {args.fallback}": PreverifyOptions(fallback=args.fallback),
        "no fallback": PreverifyOptions(fallback=0),
    }
    report: dict[str, object] = {"photos": len(photos)}
    with VisualIndex.open(args.index) as index:
        report["images"] = index.store.count_images()
        features = [index.extract(data) for _, data in photos]
        for label, preverify in settings.items():
            verify_ms, verified = [], 0
            for f in features:
                result = index.search_features(f, SearchOptions(preverify=preverify))
                verify_ms.append(result.timing_ms["verify"])
                verified += bool(result.hits) and result.hits[0].verified
            report[label] = {
                "verify_p50_ms": round(float(np.median(verify_ms)), 1),
                "verify_mean_ms": round(float(np.mean(verify_ms)), 1),
                "with_a_verified_hit": verified,
            }
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
