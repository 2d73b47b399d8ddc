"""Searching with an image already in the index, the metadata filter, `verified` and
`verified_only`, and replacing metadata, through `VisualIndex` on the demo index."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from demo_index import BuiltIndex, copy_index, described_afresh

from viewfinder.service.search.metadata_filter import FilterError, MetadataFilter, parse_filter
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.query_terms import signatures_in_postings
from viewfinder.service.search.scoring import ScoringOptions, feature_word_positions, query_vector
from viewfinder.service.search.snapshot import idf_or_uniform
from viewfinder.service.search.verification import VerifyMode
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.catalogue import MetadataError


@pytest.fixture
def index_with_copy(built_index: BuiltIndex, tmp_path: Path) -> Path:
    """The demo index plus the warped copy of coins.jpg, indexed as `copy-of-coins`."""
    path = copy_index(built_index.path, tmp_path / "index")
    query = next(q for q in built_index.collection.queries if q.image_id == "coins.jpg")
    with VisualIndex.open(path) as index:
        index.add("copy-of-coins", query.path.read_bytes(), {"kind": "copy", "n": 3})
    return path


def test_an_indexed_image_finds_its_copy_and_itself_unless_excluded(index_with_copy: Path) -> None:
    with VisualIndex.open(index_with_copy) as index:
        excluded = index.search_indexed("coins.jpg", SearchOptions(top_k=5))
        kept = index.search_indexed("coins.jpg", SearchOptions(top_k=5), exclude_self=False)
        assert index.search_indexed("no-such-image", SearchOptions()) is None
    assert excluded is not None and kept is not None
    assert "coins.jpg" not in [h.image_id for h in excluded.hits]
    top = excluded.hits[0]
    assert top.image_id == "copy-of-coins" and top.verified and top.num_inliers >= 20
    assert kept.hits[0].image_id == "coins.jpg" and kept.hits[0].verified
    # The image against itself: the identity, up to the quantised geometry.
    assert np.allclose(
        kept.hits[0].query_from_db / kept.hits[0].query_from_db[2, 2], np.eye(3), atol=0.05
    )
    assert "load" in excluded.timing_ms and excluded.num_query_features > 0


def test_an_indexed_image_reads_its_own_signatures_back_from_its_postings(
    built_index: BuiltIndex,
) -> None:
    with VisualIndex.open(built_index.path) as index:
        tree = index.require_tree()
        record, words, expected = described_afresh(index, built_index, "coins.jpg")
        with index.store.read() as reader:
            stored_words = reader.keypoints([record.pk])[record.pk][1]
            idf = idf_or_uniform(reader.stored_weighting(), tree.num_words)
            vector = query_vector(stored_words, idf, index.weighting, ScoringOptions().norm)
            postings = reader.read_postings(vector.words)
    assert np.array_equal(stored_words, words)  # the same image, described the same way
    positions = feature_word_positions(vector, stored_words)
    signatures = signatures_in_postings(postings, record.pk, positions)
    assert signatures is not None
    weighted = positions >= 0
    assert weighted.sum() > 50 and np.array_equal(signatures[weighted], expected[weighted])


def test_the_filter_keeps_only_matching_images_before_verification(
    index_with_copy: Path, built_index: BuiltIndex
) -> None:
    photo = (built_index.collection.images_dir / "coins.jpg").read_bytes()
    with VisualIndex.open(index_with_copy) as index:
        everything = index.search(photo, SearchOptions(top_k=20))
        copies = index.search(
            photo, SearchOptions(top_k=20, metadata_filter=parse_filter(["kind:copy"]))
        )
        numbers = index.search(
            photo, SearchOptions(top_k=20, metadata_filter=parse_filter(["n:3", "kind:copy"]))
        )
        nothing = index.search(
            photo, SearchOptions(top_k=20, metadata_filter=parse_filter(["n:4"]))
        )
    assert len(everything.hits) > 1
    assert [h.image_id for h in copies.hits] == ["copy-of-coins"] and copies.hits[0].verified
    assert [h.image_id for h in numbers.hits] == ["copy-of-coins"]
    assert nothing.hits == []


def test_verified_only_drops_the_unverified_padding(
    index_with_copy: Path, built_index: BuiltIndex
) -> None:
    photo = (built_index.collection.images_dir / "coins.jpg").read_bytes()
    with VisualIndex.open(index_with_copy) as index:
        padded = index.search(photo, SearchOptions(top_k=10))
        verified = index.search(photo, SearchOptions(top_k=10, verified_only=True))
        unverifiable = index.search(
            photo, SearchOptions(top_k=10, verify=VerifyMode.NONE, verified_only=True)
        )
    assert any(not h.verified for h in padded.hits)
    assert [h.image_id for h in verified.hits] == [h.image_id for h in padded.hits if h.verified]
    assert {h.image_id for h in verified.hits} >= {"coins.jpg", "copy-of-coins"}
    assert unverifiable.hits == []
    assert all(h.verified == (h.num_inliers > 0) for h in padded.hits)


def test_filter_terms_compare_json_scalars_as_text() -> None:
    f = parse_filter(
        ["city:Paris", "year:2024", "ok:true", "none:null", "ratio:0.5", "url:http://x"]
    )
    assert f.matches(
        {"city": "Paris", "year": 2024, "ok": True, "none": None, "ratio": 0.5, "url": "http://x"}
    )
    assert not f.matches(
        {"city": "Paris", "year": "2023", "ok": True, "none": None, "ratio": 0.5, "url": "http://x"}
    )
    assert not parse_filter(["tags:a"]).matches({"tags": ["a"]})
    assert not parse_filter(["city:Paris"]).matches({})
    assert parse_filter(["year:2024"]).matches(
        {"year": "2024"}
    )  # the text of the value is compared
    assert MetadataFilter().matches({}) and not MetadataFilter()
    for bad in (["city"], [":Paris"]):
        with pytest.raises(FilterError):
            parse_filter(bad)


def test_replacing_metadata_moves_the_generation_and_is_checked(index_with_copy: Path) -> None:
    with VisualIndex.open(index_with_copy) as index:
        before = index.stats()["generation"]
        record = index.update_metadata("coins.jpg", {"kind": "original"})
        assert record is not None and record.metadata == {"kind": "original"}
        assert index.get("coins.jpg").metadata == {"kind": "original"}
        assert index.stats()["generation"] > before
        assert index.update_metadata("no-such-image", {}) is None
        with pytest.raises(MetadataError):
            index.update_metadata("coins.jpg", {"x": float("nan")})
        photo_hits = index.search_indexed(
            "copy-of-coins", SearchOptions(top_k=5, metadata_filter=parse_filter(["kind:original"]))
        )
    assert photo_hits is not None and [h.image_id for h in photo_hits.hits] == ["coins.jpg"]
