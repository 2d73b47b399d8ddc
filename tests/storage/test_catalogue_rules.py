"""The rules every stored record follows (`catalogue`): the image-id grammar and the
metadata limits, on generated inputs. Whatever they accept must come back unchanged from
every serialiser a read uses; whatever they refuse must be refused with a reason, never an
exception of another kind."""

from __future__ import annotations

import json
import re
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import TypeAdapter

from viewfinder.storage.catalogue import (
    IMAGE_ID_PATTERN,
    MAX_IMAGE_ID_LENGTH,
    MAX_METADATA_BYTES,
    MAX_METADATA_DEPTH,
    MAX_METADATA_INTEGER_DIGITS,
    MAX_METADATA_KEYS,
    MAX_METADATA_STRING_LENGTH,
    MetadataError,
    check_metadata,
    image_id_problem,
    is_storable_image_id,
    metadata_from_json,
    metadata_problem,
)

RULES = settings(max_examples=100, deadline=None, derandomize=True)

#: Characters of ordinary file names (what `viewfinder build` makes ids of).
FILE_NAME_CHARACTERS = st.characters(
    categories=["L", "N"], include_characters=" -_.,()[]{}'&+=#%@!~$;^"
)
file_name = st.text(FILE_NAME_CHARACTERS, min_size=1, max_size=30).filter(
    lambda name: name not in (".", "..") and name == name.strip()
)
relative_path = (
    st.lists(file_name, min_size=1, max_size=5)
    .map("/".join)
    .filter(lambda path: len(path) <= MAX_IMAGE_ID_LENGTH and not path.endswith("/thumbnail"))
)
#: Text built to hit every rule: separators, dots, the thumbnail segment, spaces, controls, `\`.
adversarial_id = st.lists(
    st.sampled_from(
        [
            "/",
            ".",
            "..",
            "thumbnail",
            " ",
            "\u3000",
            "\x00",
            "\x1f",
            "\x85",
            "\\",
            "a",
            "é",
            "📷",
            "%2F",
            "?",
            "#",
        ]
    ),
    min_size=0,
    max_size=8,
).map("".join)


@RULES
@given(relative_path)
def test_every_relative_path_of_ordinary_file_names_is_an_id(path: str) -> None:
    assert image_id_problem(path) is None


@RULES
@given(st.one_of(adversarial_id, st.text(max_size=40), relative_path))
def test_the_grammar_and_its_regular_expression_agree(image_id: str) -> None:
    """The OpenAPI document publishes `IMAGE_ID_PATTERN`: it must say what the checks say."""
    problem = image_id_problem(image_id)
    matches = re.match(IMAGE_ID_PATTERN, image_id, re.DOTALL) is not None
    assert (problem is None) == matches, problem  # (generated text holds no lone surrogate)
    if problem is None:
        segments = image_id.split("/")
        assert "" not in segments and "." not in segments and ".." not in segments
        assert len(segments) == 1 or segments[-1] != "thumbnail"
        assert (
            image_id == image_id.strip() and "\\" not in image_id and is_storable_image_id(image_id)
        )
    else:
        assert isinstance(problem, str) and problem.startswith("an image id")


@pytest.mark.parametrize(
    "image_id",
    [
        ".",
        "..",
        "a/../b",
        "a/./b",
        "/a",
        "a/",
        "a//b",
        "a/thumbnail",
        "x/y/thumbnail",
        "a\x00b",
        "a\nb",
        "a\\b",
        " a",
        "a ",
        "\udcff.jpg",
        "",
        "x" * 1025,
    ],
)
def test_ids_no_url_can_address_are_refused(image_id: str) -> None:
    assert image_id_problem(image_id) is not None and not is_storable_image_id(image_id)


# -- metadata --------------------------------------------------------------------------------
json_scalar = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
)
json_value = st.recursive(
    json_scalar,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=20,
)
_RESPONSE = TypeAdapter(dict)


@RULES
@given(st.dictionaries(st.text(max_size=8), json_value, max_size=5))
def test_accepted_metadata_round_trips_through_every_serialiser(metadata: dict) -> None:
    problem = metadata_problem(metadata)
    if problem is not None:
        with pytest.raises(MetadataError, match=re.escape(problem[:20])):
            check_metadata(metadata)
        return
    text = json.dumps(metadata, allow_nan=False)
    assert json.loads(text) == metadata
    assert metadata_from_json(text) == metadata
    assert json.loads(_RESPONSE.dump_json(metadata)) == metadata  # pydantic's, as the responses
    assert (
        len(json.dumps(metadata, ensure_ascii=False, separators=(",", ":")).encode())
        <= MAX_METADATA_BYTES
    )


def _nested(depth: int) -> str:
    return '{"a":' * depth + "1" + "}" * depth


@pytest.mark.parametrize(
    "text, reason",
    [
        ('{"x": "\\ud800"}', "not valid Unicode"),
        (_nested(MAX_METADATA_DEPTH + 1), "deeper"),
        ('{"a":' + "[" * 1000 + "]" * 1000 + "}", "deeper"),
        ('{"a":' + "[" * 8000 + "]" * 8000 + "}", "deeper"),
        ('{"a": ' + "9" * (MAX_METADATA_INTEGER_DIGITS + 1) + "}", "digits"),
        ('{"a": ' + "9" * 5000 + "}", "digits"),
        ('{"a": NaN}', "NaN"),
        ('{"a": -Infinity}', "Infinity"),
        ('{"a": 1e400}', "range"),
        ('{"a": 1, "a": 2}', "twice"),
        ("[1, 2]", "object"),
        ("null", "object"),
        ("{not json", "not valid JSON"),
        (json.dumps({"s": "x" * (MAX_METADATA_STRING_LENGTH + 1)}), "characters"),
        (json.dumps({f"k{i}": i for i in range(MAX_METADATA_KEYS + 1)}), "keys"),
        (json.dumps({f"s{i}": "x" * MAX_METADATA_STRING_LENGTH for i in range(5)}), "bytes"),
        (" " * (4 * MAX_METADATA_BYTES) + "{}", "bytes"),
    ],
)
def test_metadata_outside_the_limits_is_refused_with_the_reason(text: str, reason: str) -> None:
    with pytest.raises(MetadataError, match=reason):
        metadata_from_json(text)


def test_metadata_at_the_limits_is_kept() -> None:
    at_limits = {
        "deep": json.loads(_nested(MAX_METADATA_DEPTH - 1)),
        "int": -int("9" * MAX_METADATA_INTEGER_DIGITS),
        "text": "é" * MAX_METADATA_STRING_LENGTH,
        "tiny": 5e-324,
        "nul": "a\x00b",
    }
    assert metadata_from_json(json.dumps(at_limits)) == at_limits


def test_python_values_json_would_change_are_refused() -> None:
    """Callers other than HTTP (the store's own users) pass Python objects: only plain JSON values
    are kept, nesting of any depth is answered without a RecursionError."""
    deep: dict = {}
    node = deep
    for _ in range(sys.getrecursionlimit() * 2):
        node["a"] = {}
        node = node["a"]
    for value, reason in (
        ({1: "int key"}, "not a string"),
        ({"t": (1, 2)}, "tuple"),
        ({"x": float("nan")}, "nan"),
        ({"b": b"bytes"}, "bytes"),
        (deep, "deeper"),
        ({"n": 10**5000}, "digits"),
    ):
        assert reason in metadata_problem(value)
