"""The keyword arguments of `Index.search` and `Index.search_image` as the engine's
`SearchOptions`.

`top_k`, `verify`, `filter` and `matches` (`return_matches`) are named parameters; any other
field of `SearchOptions` (`shortlist`, `matching`, `scoring`, `verification`, `filter_pool`,
`verified_only`, `expand`, `expansion`, `preverify`) may be given by name, and so may the
three settings the HTTP API and the command line name on their own: `min_inliers` (of
`verification`), `ranking` (`"hamming"` or `"tfidf"`, of `scoring`) and `assignment`
(`scoring.multiple_assignment`). Defaults are `SearchOptions`' own, but for the shortlist,
which is at least `top_k` long as in the HTTP API.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields, replace
from typing import Any

from viewfinder.service.search.metadata_filter import MetadataFilter, filter_from_mapping
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.scoring import RankingMode
from viewfinder.service.search.verification import VerifyMode

#: The defaults of every search.
DEFAULTS = SearchOptions()

#: A metadata filter as `search` takes it: `{key: value}` (every key must have that value,
#: a JSON scalar compared as text: see `viewfinder.service.search.metadata_filter`), a
#: `MetadataFilter`, or None (every image).
FilterInput = Mapping[str, Any] | MetadataFilter | None

#: `SearchOptions` fields that may be passed by name, besides the named parameters.
OPTION_FIELDS = frozenset(f.name for f in fields(SearchOptions)) - {
    "top_k",
    "verify",
    "metadata_filter",
    "return_matches",
}
#: The names of the HTTP API's settings that live inside a `SearchOptions` field.
NESTED_SETTINGS = frozenset({"min_inliers", "ranking", "assignment"})


def metadata_filter(value: FilterInput) -> MetadataFilter:
    """`value` as a `MetadataFilter`; `FilterError` for a mapping that is not a filter."""
    if value is None:
        return MetadataFilter()
    if isinstance(value, MetadataFilter):
        return value
    if isinstance(value, Mapping):
        return filter_from_mapping(value)
    raise TypeError(f"filter must be a mapping {{key: value}}, not {type(value).__name__}")


def search_options(
    top_k: int,
    verify: VerifyMode | str,
    filter: FilterInput,
    options: Mapping[str, Any],
    matches: bool = False,
) -> SearchOptions:
    """The `SearchOptions` of one search (see the module docstring). Raises `TypeError`
    for an unknown option and `ValueError` for a bad value (`FilterError` for the filter)."""
    unknown = set(options) - OPTION_FIELDS - NESTED_SETTINGS
    if unknown:
        accepted = ", ".join(sorted(OPTION_FIELDS | NESTED_SETTINGS))
        raise TypeError(f"unknown search options {sorted(unknown)}; accepted: {accepted}")
    given = dict(options)
    min_inliers = given.pop("min_inliers", None)
    ranking = given.pop("ranking", None)
    assignment = given.pop("assignment", None)
    if min_inliers is not None:
        verification = given.get("verification", DEFAULTS.verification)
        given["verification"] = replace(verification, min_inliers=min_inliers)
    if ranking is not None:
        scoring = given.get("scoring", DEFAULTS.scoring)
        given["scoring"] = scoring.with_ranking(RankingMode(ranking))
    if assignment is not None:
        scoring = given.get("scoring", DEFAULTS.scoring)
        given["scoring"] = replace(scoring, multiple_assignment=assignment)
    given.setdefault("shortlist", max(DEFAULTS.shortlist, top_k))
    return SearchOptions(
        top_k=top_k,
        verify=verify,
        metadata_filter=metadata_filter(filter),
        return_matches=matches,
        **given,
    )
