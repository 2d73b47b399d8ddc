"""Retrieval benchmarks: loading and validating a ``benchmark.json``.

A benchmark is a folder of images plus a ``benchmark.json`` that names the database images,
the queries with their ground truth (relevant and junk images, optional query region) and,
optionally, ground-truth homographies between image pairs. Every image path inside the file
is relative to that folder and stays relative here; :meth:`Benchmark.image_path` turns one
into a file path and :meth:`Benchmark.qualify` into the ``<folder>/<path>`` name that keeps
images of several benchmarks indexed together apart.

File format::

    {
      "name": "smvs-dvd",
      "database": ["Reference/001.jpg", ...],
      "queries": [{"image": "Canon/001.jpg", "relevant": ["Reference/001.jpg"],
                   "junk": [], "roi": null}, ...],
      "queries_in_database": false,
      "homographies": [{"src": "graf/img1.png", "dst": "graf/img3.png", "H": [[...], [...], [...]]}]
    }

``junk`` and ``roi`` may be omitted (no junk, whole image); ``homographies`` may be omitted.
Junk follows the Oxford Buildings protocol (Philbin et al., "Object retrieval with large
vocabularies and fast spatial matching", CVPR 2007): such images are dropped from a ranking
before it is scored. ``H`` maps pixel ``(x, y, 1)`` of ``src`` to ``dst``
(``x_dst ~ H @ x_src``), coordinates ``(x, y)`` as in OpenCV.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

BENCHMARK_FILENAME = "benchmark.json"
ROI_SEPARATOR = "#roi"


class BenchmarkFormatError(ValueError):
    """A ``benchmark.json`` that cannot be read or breaks the format; names the file and the problem."""

    def __init__(self, path: Path, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = path
        self.problem = problem


@dataclass(frozen=True)
class BenchmarkQuery:
    """One query and its ground truth; image paths relative to the benchmark folder."""

    image: str  # query image path
    relevant: tuple[str, ...]  # database images showing the same object or scene
    junk: tuple[str, ...]  # database images neither rewarded nor punished
    roi: tuple[float, float, float, float] | None  # (x0, y0, x1, y1) pixels of the query image, or whole image


@dataclass(frozen=True, eq=False)
class HomographyPair:
    """A ground-truth homography ``H`` (3, 3) float64 with ``x_dst ~ H @ x_src``; read-only array."""

    src: str  # image path whose pixels H maps
    dst: str  # image path H maps into
    H: np.ndarray  # (3, 3) float64, dst_from_src

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, HomographyPair):
            return NotImplemented
        return self.src == other.src and self.dst == other.dst and bool(np.array_equal(self.H, other.H))

    def __hash__(self) -> int:
        return hash((self.src, self.dst, self.H.tobytes()))


@dataclass(frozen=True)
class Benchmark:
    """A loaded benchmark; all image paths are relative to ``root``."""

    name: str  # the benchmark's own name from the file
    root: Path  # absolute folder holding benchmark.json and the images
    database: tuple[str, ...]  # images to index
    queries: tuple[BenchmarkQuery, ...]  # queries in file order
    queries_in_database: bool  # whether each query image is itself indexed
    homographies: tuple[HomographyPair, ...]  # ground-truth pairs, possibly empty

    @property
    def folder_name(self) -> str:
        """The folder's name, the prefix of qualified image names ``<folder>/<path>``."""
        return self.root.name

    def image_path(self, path: str) -> Path:
        """The file of an image named by its path relative to the folder."""
        return self.root / path

    def qualify(self, path: str) -> str:
        """The name ``<folder>/<path>`` that is unique across benchmarks indexed together."""
        return f"{self.folder_name}/{path}"

    def query_name(self, index: int) -> str:
        """The qualified name of ``queries[index]``.

        ``<folder>/<path>`` for a whole-image query and ``<folder>/<path>#roi<index>`` for a
        query with a region, ``index`` being the query's 0-based position in ``queries``.
        """
        query = self.queries[index]
        name = self.qualify(query.image)
        return name if query.roi is None else f"{name}{ROI_SEPARATOR}{index}"

    def query_names(self) -> tuple[str, ...]:
        """:meth:`query_name` of every query, in order."""
        return tuple(self.query_name(i) for i in range(len(self.queries)))


def load_benchmark(path: Path) -> Benchmark:
    """Read and validate a benchmark from its ``benchmark.json`` or from the folder holding it.

    Raises:
        BenchmarkFormatError: the file is missing, is not JSON, lacks a required key, has a
            value of the wrong type, names a relevant or junk image outside the database, a
            bad ``roi`` or an ``H`` that is not a finite (3, 3) matrix.
    """
    path = Path(path)
    file = path / BENCHMARK_FILENAME if path.is_dir() else path
    try:
        text = file.read_text(encoding="utf-8")
    except OSError as error:
        raise BenchmarkFormatError(file, f"cannot read: {error.strerror or error}") from error
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as error:
        raise BenchmarkFormatError(file, f"not valid JSON: {error}") from error
    return parse_benchmark(raw, root=file.resolve().parent, source=file)


_Fail = Callable[[str], BenchmarkFormatError]


def parse_benchmark(raw: Any, root: Path, source: Path | None = None) -> Benchmark:
    """Validate the decoded JSON of a benchmark whose images live under ``root``.

    ``source`` names the file in error messages (``root / benchmark.json`` if omitted).

    Raises:
        BenchmarkFormatError: as :func:`load_benchmark`.
    """
    file = source if source is not None else root / BENCHMARK_FILENAME

    def fail(problem: str) -> BenchmarkFormatError:
        return BenchmarkFormatError(file, problem)

    if not isinstance(raw, Mapping):
        raise fail("top level must be a JSON object")
    for key in ("name", "database", "queries", "queries_in_database"):
        if key not in raw:
            raise fail(f"missing key {key!r}")

    name = raw["name"]
    if not isinstance(name, str) or not name:
        raise fail("'name' must be a non-empty string")
    if not isinstance(raw["queries_in_database"], bool):
        raise fail("'queries_in_database' must be true or false")
    queries_in_database: bool = raw["queries_in_database"]

    database = _image_list(raw["database"], "database", fail)
    if not database:
        raise fail("'database' is empty")
    seen: set[str] = set()
    for image in database:
        if image in seen:
            raise fail(f"'database' lists {image!r} more than once")
        seen.add(image)
    in_database = frozenset(database)

    if not isinstance(raw["queries"], Sequence) or isinstance(raw["queries"], str):
        raise fail("'queries' must be a list")
    queries = tuple(
        _query(entry, f"queries[{i}]", in_database, queries_in_database, fail)
        for i, entry in enumerate(raw["queries"])
    )
    if not queries:
        raise fail("'queries' is empty")

    known_images = in_database | {q.image for q in queries}
    homographies_raw = raw.get("homographies", [])
    if homographies_raw is None:
        homographies_raw = []
    if not isinstance(homographies_raw, Sequence) or isinstance(homographies_raw, str):
        raise fail("'homographies' must be a list")
    homographies = tuple(
        _homography(entry, f"homographies[{i}]", known_images, fail)
        for i, entry in enumerate(homographies_raw)
    )

    return Benchmark(
        name=name,
        root=root,
        database=tuple(database),
        queries=queries,
        queries_in_database=queries_in_database,
        homographies=homographies,
    )


def _image_path(value: Any, where: str, fail: _Fail) -> str:
    if not isinstance(value, str) or not value:
        raise fail(f"{where} must be a non-empty string image path")
    pure = PurePosixPath(value)
    if pure.is_absolute() or ".." in pure.parts or "\\" in value:
        raise fail(f"{where} = {value!r} must be a relative path inside the benchmark folder")
    if ROI_SEPARATOR in value:
        raise fail(f"{where} = {value!r} must not contain {ROI_SEPARATOR!r}")
    return value


def _image_list(value: Any, where: str, fail: _Fail) -> list[str]:
    if not isinstance(value, Sequence) or isinstance(value, str):
        raise fail(f"{where} must be a list of image paths")
    return [_image_path(item, f"{where}[{i}]", fail) for i, item in enumerate(value)]


def _query(
    entry: Any,
    where: str,
    in_database: frozenset[str],
    queries_in_database: bool,
    fail: _Fail,
) -> BenchmarkQuery:
    if not isinstance(entry, Mapping):
        raise fail(f"{where} must be a JSON object")
    for key in ("image", "relevant"):
        if key not in entry:
            raise fail(f"{where}: missing key {key!r}")
    image = _image_path(entry["image"], f"{where}.image", fail)
    if queries_in_database and image not in in_database:
        raise fail(f"{where}.image {image!r} is not in 'database' although 'queries_in_database' is true")

    relevant = _image_list(entry["relevant"], f"{where}.relevant", fail)
    junk_raw = entry.get("junk", [])
    junk = _image_list([] if junk_raw is None else junk_raw, f"{where}.junk", fail)
    for field, images in (("relevant", relevant), ("junk", junk)):
        for image_path in images:
            if image_path not in in_database:
                raise fail(f"{where}.{field} image {image_path!r} is not in 'database'")
    if not relevant:
        raise fail(f"{where}.relevant is empty")
    overlap = sorted(set(relevant) & set(junk))
    if overlap:
        raise fail(f"{where}: {overlap[0]!r} is both relevant and junk")

    return BenchmarkQuery(
        image=image,
        relevant=tuple(dict.fromkeys(relevant)),
        junk=tuple(dict.fromkeys(junk)),
        roi=_roi(entry.get("roi"), f"{where}.roi", fail),
    )


def _roi(value: Any, where: str, fail: _Fail) -> tuple[float, float, float, float] | None:
    if value is None:
        return None
    if (
        not isinstance(value, Sequence)
        or isinstance(value, str)
        or len(value) != 4
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    ):
        raise fail(f"{where} must be null or [x0, y0, x1, y1], got {value!r}")
    x0, y0, x1, y1 = (float(v) for v in value)
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
        raise fail(f"{where} must be finite, got {value!r}")
    if x0 < 0 or y0 < 0 or not (x0 < x1 and y0 < y1):
        raise fail(f"{where} must satisfy 0 <= x0 < x1 and 0 <= y0 < y1, got {value!r}")
    return (x0, y0, x1, y1)


def _homography(entry: Any, where: str, known_images: frozenset[str], fail: _Fail) -> HomographyPair:
    if not isinstance(entry, Mapping):
        raise fail(f"{where} must be a JSON object")
    for key in ("src", "dst", "H"):
        if key not in entry:
            raise fail(f"{where}: missing key {key!r}")
    src = _image_path(entry["src"], f"{where}.src", fail)
    dst = _image_path(entry["dst"], f"{where}.dst", fail)
    for field, image in (("src", src), ("dst", dst)):
        if image not in known_images:
            raise fail(f"{where}.{field} image {image!r} is neither in 'database' nor a query")
    try:
        H = np.array(entry["H"], dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise fail(f"{where}.H must be a 3x3 matrix of numbers") from error
    if H.shape != (3, 3):
        raise fail(f"{where}.H must be a 3x3 matrix, got shape {H.shape}")
    if not np.all(np.isfinite(H)):
        raise fail(f"{where}.H must be finite")
    if abs(float(np.linalg.det(H))) <= 1e-12 * float(np.abs(H).max()) ** 3:
        raise fail(f"{where}.H is singular")
    H.setflags(write=False)
    return HomographyPair(src=src, dst=dst, H=H)
