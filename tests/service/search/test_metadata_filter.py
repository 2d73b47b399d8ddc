"""A metadata filter from a mapping (`filter_from_mapping`, the Python API's `filter=`)
holds exactly when the same terms written `key:value` (`parse_filter`, the HTTP API's and
the command line's) do."""

from __future__ import annotations

import pytest

from viewfinder.service.search.metadata_filter import (
    MAX_FILTER_TERMS,
    FilterError,
    MetadataFilter,
    filter_from_mapping,
    parse_filter,
)


def test_scalars_are_compared_as_their_json_text() -> None:
    mapping = filter_from_mapping({"city": "Paris", "year": 2024, "ok": True, "gone": None})
    assert mapping == parse_filter(["city:Paris", "year:2024", "ok:true", "gone:null"])
    assert mapping.matches({"city": "Paris", "year": 2024, "ok": True, "gone": None, "x": 1})
    assert not mapping.matches({"city": "Paris", "year": "2025", "ok": True, "gone": None})
    assert filter_from_mapping({"ratio": 2.5}).matches({"ratio": 2.5})
    assert filter_from_mapping({}) == MetadataFilter() and not filter_from_mapping({})


def test_a_key_may_hold_a_colon_which_key_value_text_cannot_say() -> None:
    terms = filter_from_mapping({"ns:key": "a:b"})
    assert terms.terms == (("ns:key", "a:b"),)
    assert terms.matches({"ns:key": "a:b"}) and not terms.matches({"ns": "key:a:b"})
    assert parse_filter(["ns:key:a:b"]).terms == (("ns", "key:a:b"),)


@pytest.mark.parametrize(
    ("terms", "message"),
    [
        ({"": "x"}, "filter key '' is not a non-empty string"),
        ({1: "x"}, "filter key 1 is not a non-empty string"),
        ({"tags": ["a"]}, "filter value of 'tags' must be a string, number, boolean or None"),
        ({"nested": {"a": 1}}, "not dict"),
        ({f"k{i}": i for i in range(MAX_FILTER_TERMS + 1)}, "at most 20 filter terms"),
    ],
)
def test_what_cannot_be_a_filter_is_refused_saying_why(terms: dict, message: str) -> None:
    with pytest.raises(FilterError, match=message):
        filter_from_mapping(terms)
