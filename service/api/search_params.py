"""The search parameters that the HTTP API (`POST /v1/search`) and the command line
(`viewfinder query`, `eval`, `bench scale`) share: one model, its defaults taken from
`SearchOptions`, its descriptions used as the API's documentation and the flags' help.
"""

from __future__ import annotations

from dataclasses import replace

from pydantic import BaseModel, ConfigDict, Field

from viewfinder.service.api.schemas import MAX_MIN_INLIERS, MAX_TOP_K
from viewfinder.service.search.edge_verification import ChamferMode
from viewfinder.service.search.metadata_filter import MetadataFilter
from viewfinder.service.search.query import MatchingMode, SearchOptions
from viewfinder.service.search.scoring import Norm, RankingMode
from viewfinder.service.search.verification import MAX_INLIER_PAIRS, VerifyMode

_S = SearchOptions()
#: The most leaves a query descriptor may be assigned to (`assignment`): more than a node's
#: children would add nothing.
MAX_ASSIGNMENT = 16


class SearchParams(BaseModel):
    """How one search ranks, verifies and returns its hits."""

    model_config = ConfigDict(frozen=True)

    top_k: int = Field(
        _S.top_k,
        ge=1,
        le=MAX_TOP_K,
        description="Hits returned (at most the server's `max_top_k`).",
    )
    verify: VerifyMode = Field(_S.verify, description="Spatial verification of the shortlist.")
    min_inliers: int = Field(
        _S.min_inliers, ge=4, le=MAX_MIN_INLIERS, description="Inliers a verified hit needs."
    )
    matching: MatchingMode = Field(
        _S.matching,
        description="How tentative matches are formed: nearest-neighbour descriptor codes (when "
        "the index keeps them) or shared visual words.",
    )
    ranking: RankingMode = Field(
        _S.scoring.ranking,
        description="Bag-of-words ranking: Hamming embedding (when the index's postings carry "
        "signatures) or plain tf-idf.",
    )
    assignment: int = Field(
        _S.scoring.multiple_assignment,
        ge=1,
        le=MAX_ASSIGNMENT,
        description="Multiple assignment, with `ranking=hamming`: each query descriptor also "
        "votes in up to this many − 1 neighbouring leaves of the vocabulary, so that a match "
        "the vocabulary split still votes; 1, its own leaf only (a faster ranking). No effect "
        "on a search by `image_id`, which ranks with the image's stored words.",
    )
    expand: bool = Field(
        _S.expand,
        description="Query expansion: rank again with the features of the best verified hits "
        "added, and verify the new candidates (no effect with `verify=none`).",
    )
    chamfer: ChamferMode = Field(
        _S.chamfer,
        description="Edge verification (chamfer matching on the query's distance transform): "
        "`rescue` verifies, by its edges, a hit whose keypoints were too few when no hit is "
        "verified by keypoints (`verified_by: edges`); `confirm` makes a hit with few keypoint "
        "inliers also pass the edge test (`both`) or lose its verification; `all` does both; "
        "`off`, keypoints only. No effect with `verify=none` or a search by `image_id`.",
    )
    verified_only: bool = Field(
        _S.verified_only,
        description="Only hits confirmed by spatial verification (none with `verify=none`).",
    )
    return_matches: bool = Field(
        _S.return_matches,
        description="Give each verified hit its inlier matches, `[query_x, query_y, db_x, "
        "db_y]` in original pixels of the query and of the database image (at most "
        f"{MAX_INLIER_PAIRS} a hit).",
    )

    @classmethod
    def help(cls, name: str) -> str:
        """The description of the field `name`, as the command line's help."""
        return cls.model_fields[name].description or ""

    def options(
        self,
        shortlist: int = _S.shortlist,
        norm: Norm = _S.scoring.norm,
        metadata_filter: MetadataFilter = MetadataFilter(),
        fallback: int = _S.preverify.fallback,
    ) -> SearchOptions:
        """These parameters as `SearchOptions` (defaults live there), with the settings that
        only one of the two interfaces sets: the `shortlist` length, the bag-of-words
        `norm`, a `metadata_filter` and the `fallback` of an unsure ranking."""
        return SearchOptions(
            top_k=self.top_k,
            verify=self.verify,
            shortlist=shortlist,
            matching=self.matching,
            scoring=replace(
                _S.scoring.with_ranking(self.ranking),
                norm=norm,
                multiple_assignment=self.assignment,
            ),
            verification=replace(_S.verification, min_inliers=self.min_inliers),
            metadata_filter=metadata_filter,
            verified_only=self.verified_only,
            expand=self.expand,
            return_matches=self.return_matches,
            chamfer=self.chamfer,
            preverify=replace(_S.preverify, fallback=fallback),
        )
