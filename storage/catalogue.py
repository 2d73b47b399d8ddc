"""The image catalogue: records of indexed images (no pixels, no features), and the rules a
record must follow to be stored: the image-id grammar and the metadata limits.

Every write path (the HTTP add, `viewfinder build`, any caller of `IndexStore.add_images`)
goes through `check_storable`, so nothing is stored that a later read cannot return as it
was given: an id that every URL client can address, metadata that every backend keeps and
every JSON serialiser writes back unchanged.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import numpy as np
from sqlalchemy import Row

#: Longest image id the catalogue holds, characters (`schema.images.image_id`). Its URL,
#: percent-encoded, stays under 13 kB: within the request-line limits of HTTP servers.
MAX_IMAGE_ID_LENGTH = 1024

#: The characters Unicode calls White_Space, less the control characters (refused anyway).
SPACE_CHARACTERS = " \u00a0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000"

#: The image-id grammar as one regular expression (Python's and ECMAScript's syntax alike,
#: as OpenAPI's `pattern`): 1 … `MAX_IMAGE_ID_LENGTH` characters, no control character
#: (C0, DEL, C1) nor `\`, no space character at either end, `/`-separated segments that are
#: neither empty nor `.` nor `..`, and, when there are several, a last one other than
#: `thumbnail`. Lone surrogates (not Unicode text) are refused besides.
IMAGE_ID_PATTERN = (
    f"^(?![{SPACE_CHARACTERS}])(?!.*[{SPACE_CHARACTERS}]$)"  # no space at either end
    r"(?!/)(?!.*/$)(?!.*//)"  # no empty segment
    r"(?!(?:.*/)?\.\.?(?:/|$))"  # no `.` or `..` segment
    r"(?!.+/thumbnail$)"  # not the thumbnail route of another id
    rf"[^\u0000-\u001f\u007f-\u009f\\]{{1,{MAX_IMAGE_ID_LENGTH}}}$"
)

_IMAGE_ID = re.compile(IMAGE_ID_PATTERN, re.DOTALL)
_CONTROL = re.compile(r"[\u0000-\u001f\u007f-\u009f]")
_SPACE = re.compile(f"[{SPACE_CHARACTERS}]")

#: Metadata limits (every write path): its compact JSON text in UTF-8, bytes …
MAX_METADATA_BYTES = 16 * 1024
#: … (the JSON text a client sends, with its spaces and `\u` escapes, at most 4 times that) …
MAX_METADATA_TEXT_BYTES = 4 * MAX_METADATA_BYTES
#: … objects and arrays nested, the metadata object itself counting 1 …
MAX_METADATA_DEPTH = 16
#: … members of all its objects together …
MAX_METADATA_KEYS = 256
#: … characters of any key or string …
MAX_METADATA_STRING_LENGTH = 4096
#: … and digits of any integer (Python refuses to read more than 4300).
MAX_METADATA_INTEGER_DIGITS = 100


class MetadataError(ValueError):
    """Metadata that cannot be stored as it is; the message says why."""


def is_storable_text(value: str) -> bool:
    """Whether every backend stores and compares `value` as it is: no NUL character
    (PostgreSQL's text types refuse one) and no lone surrogate (no driver can encode one in
    UTF-8; Python decodes undecodable file names to them)."""
    if "\x00" in value:
        return False
    return _is_unicode(value)


def _is_unicode(value: str) -> bool:
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def image_id_problem(image_id: object) -> str | None:
    """Why `image_id` cannot name an image (see `IMAGE_ID_PATTERN`), or None when it can.

    The grammar keeps every id addressable as `/v1/images/{id}` once percent-encoded: URL
    clients remove `.` and `..` segments and may merge `//`, browsers read `\\` as `/`, an
    id ending in `/thumbnail` would be taken for the thumbnail of another, and PostgreSQL
    refuses NUL. Any relative path of ordinary file names (`photos/2024/IMG 0042 (1).jpg`)
    is an id."""
    if not isinstance(image_id, str):
        return "an image id must be a string"
    if not 0 < len(image_id) <= MAX_IMAGE_ID_LENGTH:
        return f"an image id has 1–{MAX_IMAGE_ID_LENGTH} characters (this one has {len(image_id)})"
    if not _is_unicode(image_id):
        return "an image id must be valid Unicode (it holds a lone surrogate)"
    if _IMAGE_ID.match(image_id):
        return None
    control = _CONTROL.search(image_id)
    if control:
        return (
            "an image id holds no control character "
            f"(U+{ord(control.group()):04X} at {control.start()})"
        )
    if "\\" in image_id:
        return "an image id holds no '\\' (browsers read it as '/')"
    if _SPACE.match(image_id[0]) or _SPACE.match(image_id[-1]):
        return "an image id neither begins nor ends with a space"
    segments = image_id.split("/")
    if "" in segments:
        return "an image id has no empty segment (no leading, trailing or doubled '/')"
    if "." in segments or ".." in segments:
        return "an image id has no '.' or '..' segment (URL clients remove them)"
    return "an image id does not end in '/thumbnail' (the URL of another image's thumbnail)"


def is_storable_image_id(image_id: str) -> bool:
    """Whether `image_id` can name an image (`image_id_problem`). No stored image has any
    other id, so a lookup of one finds nothing."""
    return image_id_problem(image_id) is None


_SCALARS = (str, int, float, bool, type(None))
#: Bits of the smallest integer with one digit too many.
_MAX_INTEGER_BITS = (10**MAX_METADATA_INTEGER_DIGITS).bit_length()


def metadata_problem(value: object) -> str | None:
    """Why `value` cannot be stored as an image's metadata, or None when it can.

    Metadata is a JSON object of plain values (`dict`, `list`, `str`, `int`, `float`,
    `bool`, `None`; string keys) within the `MAX_METADATA_*` limits, with no NaN or
    infinity (JSON has no token for them: PostgreSQL refuses them, responses would turn them
    into `null`) and no lone surrogate (no UTF-8 encoder writes one). Within these limits
    it is written back unchanged by every JSON serialiser (the standard library's,
    pydantic's), whose own limits (nesting, integer digits) are far beyond. Iterative:
    nesting of any depth gives an answer, not a `RecursionError`."""
    if type(value) is not dict:
        return "metadata must be a JSON object"
    num_keys = 0
    stack: list[tuple[object, int, str]] = [(value, 1, "metadata")]
    while stack:
        item, depth, where = stack.pop()
        kind = type(item)
        if kind is dict or kind is list:
            if depth > MAX_METADATA_DEPTH:
                return f"{where}: nested deeper than {MAX_METADATA_DEPTH} levels"
            if kind is dict:
                num_keys += len(item)
                if num_keys > MAX_METADATA_KEYS:
                    return f"metadata has more than {MAX_METADATA_KEYS} keys in all"
                for key, member in item.items():
                    if type(key) is not str:
                        return f"{where}: key {key!r} is not a string"
                    problem = _text_problem(key, f"{where}: key")
                    if problem:
                        return problem
                    stack.append((member, depth + 1, f"{where}.{key[:40]}"))
            else:
                stack.extend((member, depth + 1, f"{where}[{i}]") for i, member in enumerate(item))
        elif kind is str:
            problem = _text_problem(item, where)
            if problem:
                return problem
        elif kind is float:
            if not math.isfinite(item):
                return f"{where}: {item} is not a JSON number"
        elif kind is int:
            # Bits first: `str` of an integer past 4300 digits raises.
            if (
                item.bit_length() > _MAX_INTEGER_BITS
                or len(str(abs(item))) > MAX_METADATA_INTEGER_DIGITS
            ):
                return f"{where}: an integer of more than {MAX_METADATA_INTEGER_DIGITS} digits"
        elif kind not in _SCALARS:
            return f"{where}: a {kind.__name__} is not a JSON value"
    size = len(json.dumps(value, ensure_ascii=False, separators=(",", ":")).encode("utf-8"))
    if size > MAX_METADATA_BYTES:
        return f"metadata takes {size} bytes as JSON, more than {MAX_METADATA_BYTES}"
    return None


def _text_problem(text: str, where: str) -> str | None:
    if len(text) > MAX_METADATA_STRING_LENGTH:
        return f"{where}: a string of more than {MAX_METADATA_STRING_LENGTH} characters"
    if not _is_unicode(text):
        return f"{where}: a string that is not valid Unicode (a lone surrogate)"
    return None


def check_metadata(value: object) -> dict[str, Any]:
    """`value` itself when it can be stored as metadata (`metadata_problem`), else a
    `MetadataError` saying why."""
    problem = metadata_problem(value)
    if problem:
        raise MetadataError(problem)
    return value  # type: ignore[return-value]  # a dict, checked


def metadata_from_json(text: str) -> dict[str, Any]:
    """Metadata from its JSON text, checked (`check_metadata`); a `MetadataError` for text
    that is not one JSON object within the limits. Stricter than `json.loads` where that is
    lenient: `NaN` and `Infinity` (not JSON), `1e400` (read as infinity) and a key given
    twice (only the last would be kept) are refused, and the text's size is checked before
    it is parsed."""
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > MAX_METADATA_TEXT_BYTES:
        raise MetadataError(f"metadata takes {size} bytes, more than {MAX_METADATA_TEXT_BYTES}")
    try:
        parsed = json.loads(
            text,
            parse_constant=_refuse(lambda name: f"{name} is not a JSON value"),
            parse_float=_finite,
            parse_int=_bounded_int,
            object_pairs_hook=_unique_keys,
        )
    except json.JSONDecodeError as exc:
        raise MetadataError(
            f"metadata is not valid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})"
        ) from exc
    except RecursionError as exc:  # the parser's own guard, far past MAX_METADATA_DEPTH
        raise MetadataError(f"metadata: nested deeper than {MAX_METADATA_DEPTH} levels") from exc
    return check_metadata(parsed)


def _refuse(message: Callable[[str], str]) -> Callable[[str], Any]:
    def refuse(text: str) -> Any:
        raise MetadataError(f"metadata: {message(text)}")

    return refuse


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise MetadataError(f"metadata: {text[:40]} is out of the range of a 64-bit float")
    return value


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_METADATA_INTEGER_DIGITS:
        raise MetadataError(
            f"metadata: an integer of more than {MAX_METADATA_INTEGER_DIGITS} digits"
        )
    return int(text)


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    result = dict(pairs)
    if len(result) != len(pairs):
        seen: set[str] = set()
        twice = next(key for key, _ in pairs if key in seen or seen.add(key))
        raise MetadataError(f"metadata: key {twice[:40]!r} is given twice")
    return result


def check_storable(image: NewImage) -> None:
    """Raise `ValueError` unless every backend can store `image`'s record as it is and
    give it back unchanged: its id (`image_id_problem`), its source path (storable text)
    and its metadata (`metadata_problem`)."""
    problem = image_id_problem(image.image_id)
    if problem:
        raise ValueError(f"image id {image.image_id!r} cannot be stored: {problem}")
    if image.source_path is not None and not is_storable_text(image.source_path):
        raise ValueError(
            f"source path {image.source_path!r} of {image.image_id!r} cannot be stored: "
            "it must be valid Unicode without NUL"
        )
    problem = metadata_problem(image.metadata if image.metadata is not None else {})
    if problem:
        raise MetadataError(f"metadata of {image.image_id!r} cannot be stored: {problem}")


def utc(moment: datetime) -> datetime:
    """A stored time as an aware UTC datetime, whatever the backend gives back: SQLite
    drops the zone (times are written in UTC), PostgreSQL answers in the session's zone."""
    return (
        moment.replace(tzinfo=timezone.utc)
        if moment.tzinfo is None
        else moment.astimezone(timezone.utc)
    )


@dataclass(frozen=True)
class ImageRecord:
    """One indexed image as stored; `image_id` is the caller's name for it."""

    image_id: str
    width: int  # px
    height: int  # px
    num_features: int
    added_at: datetime  # aware, UTC
    source_path: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    pk: int = 0  # internal row id, used by postings

    @classmethod
    def from_row(cls, row: Row) -> ImageRecord:
        m = row._mapping
        return cls(
            image_id=m["image_id"],
            width=m["width"],
            height=m["height"],
            num_features=m["num_features"],
            added_at=utc(m["added_at"]),
            source_path=m["source_path"],
            metadata=dict(m["metadata"] or {}),
            pk=m["pk"],
        )


@dataclass(frozen=True)
class NewImage:
    """An image ready to be written: its record fields plus features quantised to words.

    `keypoints` is `(N, 4) float32` (x, y, scale, angle); `words` is `(N,) int32`;
    `codes`, when the index keeps descriptor codes, is `(N, width) int8` (bytes per feature);
    `signatures`, when its vocabulary has a Hamming embedding, `(N,) uint64`; `geometry` the
    features' angle and scale codes `(N,) uint16` (`viewfinder.indexer.keypoint_geometry`),
    for weak geometric consistency; all in keypoint order.
    """

    image_id: str
    width: int
    height: int
    keypoints: Any
    words: Any
    source_path: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    thumbnail_jpeg: bytes | None = None
    codes: Any = None
    signatures: Any = None
    geometry: Any = None


def batch_column(batch: Sequence[NewImage], name: str, dtype: type) -> np.ndarray | None:
    """The batch's per-keypoint `name` values (`signatures` `(N,) uint64`, `geometry`
    `(N,) uint16`) in keypoint order, or None unless every image has them (a segment's
    postings either all carry them or none do)."""
    if not batch or any(getattr(im, name) is None for im in batch):
        return None
    parts = []
    for im in batch:
        values = np.asarray(getattr(im, name))
        if values.dtype != dtype or values.shape != (len(im.words),):
            raise ValueError(
                f"{name} {values.dtype}{values.shape} of {im.image_id!r} do not "
                f"match its {len(im.words)} keypoints"
            )
        parts.append(values)
    return np.concatenate(parts)
