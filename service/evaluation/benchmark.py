"""Retrieval benchmarks: loading and validating a `benchmark.json`.

A benchmark is a folder of images plus a `benchmark.json` that names the database images,
the queries with their ground truth (relevant and junk images, optional query region) and,
optionally, ground-truth homographies between image pairs. Every image path inside the file
is relative to that folder and stays relative here; `Benchmark.image_path` turns one
into a file path and `Benchmark.qualify` into the `<folder>/<path>` name that keeps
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

`junk` and `roi` may be omitted (no junk, whole image); `homographies` may be omitted.
Junk follows the Oxford Buildings protocol (Philbin et al., "Object retrieval with large
vocabularies and fast spatial matching", CVPR 2007): such images are dropped from a ranking
before it is scored. `H` maps pixel `(x, y, 1)` of `src` to `dst`
(`x_dst ~ H @ x_src`), coordinates `(x, y)` as in OpenCV.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Annotated, Any

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    FiniteFloat,
    StrictBool,
    ValidationError,
    field_validator,
    model_validator,
)

from viewfinder.service.search.region import parse_roi

BENCHMARK_FILENAME = "benchmark.json"
ROI_SEPARATOR = "#roi"


class BenchmarkFormatError(ValueError):
    """A `benchmark.json` that cannot be read or breaks the format.

    The message names the file and the problem."""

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
    roi: (
        tuple[float, float, float, float] | None
    )  # (x0, y0, x1, y1) pixels of the query image, or whole image


@dataclass(frozen=True, eq=False)
class HomographyPair:
    """A ground-truth homography `H` (3, 3) float64 with `x_dst ~ H @ x_src`.

    `H` is a read-only array."""

    src: str  # image path whose pixels H maps
    dst: str  # image path H maps into
    H: np.ndarray  # (3, 3) float64, dst_from_src

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, HomographyPair):
            return NotImplemented
        return (
            self.src == other.src
            and self.dst == other.dst
            and bool(np.array_equal(self.H, other.H))
        )

    def __hash__(self) -> int:
        return hash((self.src, self.dst, self.H.tobytes()))


@dataclass(frozen=True)
class Benchmark:
    """A loaded benchmark; all image paths are relative to `root`."""

    name: str  # the benchmark's own name from the file
    root: Path  # absolute folder holding benchmark.json and the images
    database: tuple[str, ...]  # images to index
    queries: tuple[BenchmarkQuery, ...]  # queries in file order
    queries_in_database: bool  # whether each query image is itself indexed
    homographies: tuple[HomographyPair, ...]  # ground-truth pairs, possibly empty

    @property
    def folder_name(self) -> str:
        """The folder's name, the prefix of qualified image names `<folder>/<path>`."""
        return self.root.name

    def image_path(self, path: str) -> Path:
        """The file of an image named by its path relative to the folder."""
        return self.root / path

    def qualify(self, path: str) -> str:
        """The name `<folder>/<path>` that is unique across benchmarks indexed together."""
        return f"{self.folder_name}/{path}"

    def query_name(self, index: int) -> str:
        """The qualified name of `queries[index]`.

        `<folder>/<path>` for a whole-image query and `<folder>/<path>#roi<index>` for a
        query with a region, `index` being the query's 0-based position in `queries`.
        """
        query = self.queries[index]
        name = self.qualify(query.image)
        return name if query.roi is None else f"{name}{ROI_SEPARATOR}{index}"

    def query_names(self) -> tuple[str, ...]:
        """`query_name` of every query, in order."""
        return tuple(self.query_name(i) for i in range(len(self.queries)))


def load_benchmark(path: Path) -> Benchmark:
    """Read and validate a benchmark from its `benchmark.json` or from the folder holding it.

    Raises `BenchmarkFormatError` when the file is missing, is not JSON, lacks a required
    key, has a value of the wrong type, names a relevant or junk image outside the database,
    a query whose only relevant image is itself (with `queries_in_database`: it is left out
    of its own ranking), a bad `roi` or an `H` that is not a finite (3, 3) matrix.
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


def parse_benchmark(raw: Any, root: Path, source: Path | None = None) -> Benchmark:
    """Validate the decoded JSON of a benchmark whose images live under `root`.

    `source` names the file in error messages (`root / benchmark.json` if omitted). Raises
    `BenchmarkFormatError` as `load_benchmark` does.
    """
    try:
        data = _BenchmarkFile.model_validate(raw)
    except ValidationError as error:
        raise BenchmarkFormatError(source or root / BENCHMARK_FILENAME, _problem(error)) from error
    return Benchmark(
        name=data.name,
        root=root,
        database=tuple(data.database),
        queries=tuple(
            BenchmarkQuery(
                image=q.image, relevant=tuple(q.relevant), junk=tuple(q.junk), roi=parse_roi(q.roi)
            )
            for q in data.queries
        ),
        queries_in_database=data.queries_in_database,
        homographies=tuple(_homography_pair(h) for h in data.homographies or ()),
    )


def _where(loc: Sequence[str | int]) -> str:
    """A location as written in messages.

    `("queries", 3, "relevant")` → `queries[3].relevant`."""
    return "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in loc).lstrip(".")


def _problem(error: ValidationError) -> str:
    """The first error of `error` as `<location>: <what is wrong>`."""
    first = error.errors(include_url=False)[0]
    loc, kind = first["loc"], first["type"]
    if kind == "missing":
        return (
            f"{_where(loc[:-1])}: missing key {loc[-1]!r}"
            if len(loc) > 1
            else f"missing key {loc[-1]!r}"
        )
    if kind == "model_type":
        return f"{_where(loc) or 'the top level'} must be a JSON object"
    # Our validators' own messages, without pydantic's "Value error, " prefix; cross-field ones
    # (raised at the top level, empty location) name their location themselves.
    message = str(first["ctx"]["error"]) if kind == "value_error" else first["msg"]
    return f"{_where(loc)}: {message}" if loc else message


def _relative_image_path(value: str) -> str:
    pure = PurePosixPath(value)
    if pure.is_absolute() or ".." in pure.parts or "\\" in value:
        raise ValueError(f"{value!r} must be a relative path inside the benchmark folder")
    if ROI_SEPARATOR in value:
        raise ValueError(f"{value!r} must not contain {ROI_SEPARATOR!r}")
    return value


#: An image path relative to the benchmark folder.
_ImagePath = Annotated[str, Field(min_length=1), AfterValidator(_relative_image_path)]
#: A row of a homography.
_Row = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]


class _Model(BaseModel):
    # JSON types only: no "1" for 1, no 1 for true, no booleans for numbers. Unknown keys are
    # ignored.
    model_config = ConfigDict(strict=True, frozen=True)


class _Query(_Model):
    """One entry of `queries`."""

    image: _ImagePath
    relevant: list[_ImagePath] = Field(min_length=1)
    junk: list[_ImagePath] | None = []  # null → []
    roi: list[FiniteFloat] | None = None

    @field_validator("relevant", "junk")
    @classmethod
    def _collapse_duplicates(cls, images: list[str] | None) -> list[str]:
        return list(dict.fromkeys(images or []))

    @field_validator("roi")
    @classmethod
    def _check_roi(cls, roi: list[float] | None) -> list[float] | None:
        region = parse_roi(roi)  # RoiError is a ValueError: four numbers, x0 < x1, y0 < y1
        if region is not None and (region[0] < 0 or region[1] < 0):
            raise ValueError(f"must satisfy 0 <= x0 < x1 and 0 <= y0 < y1, got {roi!r}")
        return roi

    @model_validator(mode="after")
    def _junk_not_relevant(self) -> _Query:
        overlap = [image for image in self.relevant if image in self.junk]
        if overlap:
            raise ValueError(f"{overlap[0]!r} is both relevant and junk")
        return self


class _Homography(_Model):
    """One entry of `homographies`."""

    src: _ImagePath
    dst: _ImagePath
    H: Annotated[list[_Row], Field(min_length=3, max_length=3)]

    @field_validator("H")
    @classmethod
    def _non_singular(cls, rows: list[list[float]]) -> list[list[float]]:
        matrix = np.array(rows, dtype=np.float64)
        if abs(float(np.linalg.det(matrix))) <= 1e-12 * float(np.abs(matrix).max()) ** 3:
            raise ValueError("matrix is singular")
        return rows


class _BenchmarkFile(_Model):
    """The whole file; cross-field rules (images known, queries in the database) checked last."""

    name: str = Field(min_length=1)
    queries_in_database: StrictBool
    database: list[_ImagePath] = Field(min_length=1)
    queries: list[_Query] = Field(min_length=1)
    homographies: list[_Homography] | None = None

    @field_validator("database")
    @classmethod
    def _unique(cls, database: list[str]) -> list[str]:
        repeated = [image for image, count in Counter(database).items() if count > 1]
        if repeated:
            raise ValueError(f"lists {repeated[0]!r} more than once")
        return database

    @model_validator(mode="after")
    def _images_known(self) -> _BenchmarkFile:
        database = frozenset(self.database)
        for i, query in enumerate(self.queries):
            if self.queries_in_database and query.image not in database:
                raise ValueError(
                    f"queries[{i}].image: {query.image!r} is not in 'database' although "
                    "'queries_in_database' is true"
                )
            if self.queries_in_database and set(query.relevant) == {query.image}:
                # A query is left out of its own ranking: nothing relevant would be left.
                raise ValueError(
                    f"queries[{i}].relevant: lists only the query image {query.image!r}, "
                    "which is left out of its own ranking when 'queries_in_database' is true: "
                    "name at least one other image"
                )
            for field, images in (("relevant", query.relevant), ("junk", query.junk)):
                outside = [image for image in images if image not in database]
                if outside:
                    raise ValueError(f"queries[{i}].{field}: {outside[0]!r} is not in 'database'")
        known = database | {query.image for query in self.queries}
        for i, pair in enumerate(self.homographies or ()):
            for field, image in (("src", pair.src), ("dst", pair.dst)):
                if image not in known:
                    raise ValueError(
                        f"homographies[{i}].{field}: {image!r} is neither in 'database' nor a query"
                    )
        return self


def _homography_pair(pair: _Homography) -> HomographyPair:
    H = np.array(pair.H, dtype=np.float64)
    H.setflags(write=False)
    return HomographyPair(src=pair.src, dst=pair.dst, H=H)
