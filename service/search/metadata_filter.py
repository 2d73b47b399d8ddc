"""Restricting a search to images whose metadata has given values.

A filter is a conjunction of `key:value` terms on the top-level keys of an image's
metadata. A term holds when the key is present, its value is a JSON scalar (string,
number, boolean or null), and that scalar written as text equals `value`: a string as it
is, a number as JSON writes it (`3`, `2.5`), `true`/`false`, `null`. Objects and arrays
never match, nor does a missing key. The query pipeline applies it to the bag-of-words
candidates before verification (see `viewfinder.service.search.query`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

#: Terms one filter may have.
MAX_FILTER_TERMS = 20


class FilterError(ValueError):
    """A filter term that cannot be read."""


def scalar_text(value: object) -> str | None:
    """`value` written as the filter compares it, or None when it is not a JSON scalar."""
    if isinstance(value, str):
        return value
    if value is None or isinstance(value, (bool, int, float)):
        return json.dumps(value)
    return None


@dataclass(frozen=True)
class MetadataFilter:
    """`terms`: `(key, value)` pairs that must all hold; empty, every image passes."""

    terms: tuple[tuple[str, str], ...] = ()

    def __bool__(self) -> bool:
        return bool(self.terms)

    def matches(self, metadata: Mapping[str, Any]) -> bool:
        """Whether every term holds for `metadata` (see the module's docstring)."""
        return all(
            key in metadata and scalar_text(metadata[key]) == value for key, value in self.terms
        )


def _bounded(parsed: list[tuple[str, str]]) -> MetadataFilter:
    """The filter of `parsed` `(key, value)` terms; `FilterError` past `MAX_FILTER_TERMS`."""
    if len(parsed) > MAX_FILTER_TERMS:
        raise FilterError(
            f"at most {MAX_FILTER_TERMS} filter terms are accepted, got {len(parsed)}"
        )
    return MetadataFilter(tuple(parsed))


def parse_filter(terms: Iterable[str]) -> MetadataFilter:
    """A filter from `key:value` strings (split at the first `:`, so values may hold `:`;
    the key must not be empty). Raises `FilterError` saying which term is wrong."""
    parsed = []
    for term in terms:
        key, colon, value = term.partition(":")
        if not colon or not key:
            raise FilterError(
                f"filter {term!r} is not key:value (a non-empty key, then ':', then the value)"
            )
        parsed.append((key, value))
    return _bounded(parsed)


def filter_from_mapping(terms: Mapping[str, object]) -> MetadataFilter:
    """A filter from `{key: value}`: each value a JSON scalar, compared as `scalar_text`
    writes it (`{"year": 2020}` is the term `year:2020`). Raises `FilterError` for an empty
    key, a value that is not a scalar, or more than `MAX_FILTER_TERMS` terms."""
    parsed = []
    for key, value in terms.items():
        text = scalar_text(value)
        if not isinstance(key, str) or not key:
            raise FilterError(f"filter key {key!r} is not a non-empty string")
        if text is None:
            raise FilterError(
                f"filter value of {key!r} must be a string, number, boolean or None, "
                f"not {type(value).__name__}"
            )
        parsed.append((key, text))
    return _bounded(parsed)
