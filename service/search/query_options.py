"""The settings of one query (`SearchOptions`): how it ranks, verifies and returns its hits.
Defaults live here; the HTTP API, the command line and the Python API map onto them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from viewfinder.service.search.edge_verification import ChamferMode, EdgeOptions
from viewfinder.service.search.expansion import ExpansionOptions
from viewfinder.service.search.metadata_filter import MetadataFilter
from viewfinder.service.search.preverify import PreverifyOptions
from viewfinder.service.search.scoring import ScoringOptions
from viewfinder.service.search.verification import VerificationOptions, VerifyMode


class MatchingMode(str, Enum):
    """How tentative matches are formed for verification."""

    DESCRIPTORS = "descriptors"  # nearest-neighbour descriptor codes (when the index keeps them)
    WORDS = "words"  # shared visual words


@dataclass(frozen=True)
class SearchOptions:
    """Per-query settings."""

    top_k: int = 10  # hits returned
    shortlist: int = 100  # bag-of-words candidates passed to spatial verification
    verify: VerifyMode = VerifyMode.RANSAC
    # Tentative matches for verification; an index without descriptor codes uses words.
    matching: MatchingMode = MatchingMode.DESCRIPTORS
    scoring: ScoringOptions = ScoringOptions()  # tf-idf ranking
    # Matching, verifiers and the inliers a verified hit needs (`min_inliers`).
    verification: VerificationOptions = field(default_factory=VerificationOptions)
    # Only images whose metadata passes are shortlisted (empty: every image).
    metadata_filter: MetadataFilter = MetadataFilter()
    # With a filter, the best this many bag-of-words candidates are filtered, and the
    # shortlist taken from those that pass (the filter reads their records, in one query).
    filter_pool: int = 2000
    verified_only: bool = False  # leave out hits that verification did not confirm
    # Average query expansion from the verified hits (`viewfinder.service.search.expansion`):
    # rank again with their features added, verify the new shortlist's unverified candidates.
    expand: bool = False
    expansion: ExpansionOptions = ExpansionOptions()
    # The vote of a long candidate list before full verification (`preverify`; needs the
    # ranking's weak geometric consistency).
    preverify: PreverifyOptions = PreverifyOptions()
    # Each verified hit carries its inlier pairs (`Hit.matches`, at most MAX_INLIER_PAIRS).
    return_matches: bool = False
    # Edge verification (`edge_stage`): where the edges of database images, placed by a
    # pose, must land on the query's edges (rescue, confirm, all; off).
    chamfer: ChamferMode = ChamferMode.RESCUE
    edges: EdgeOptions = EdgeOptions()

    def __post_init__(self) -> None:
        # Plain strings are accepted and checked: ValueError names the bad value.
        object.__setattr__(self, "verify", VerifyMode(self.verify))
        object.__setattr__(self, "matching", MatchingMode(self.matching))
        object.__setattr__(self, "chamfer", ChamferMode(self.chamfer))
        if self.top_k < 1 or self.shortlist < 1 or self.filter_pool < 1:
            raise ValueError("top_k, shortlist and filter_pool must be at least 1")

    @property
    def min_inliers(self) -> int:
        return self.verification.min_inliers

    @property
    def grey_side(self) -> int:
        """The side (px) a query's grey image is kept at for edge verification; 0 when it
        does not run."""
        if self.chamfer is ChamferMode.OFF or self.verify is VerifyMode.NONE:
            return 0
        return self.edges.chamfer.query_side
