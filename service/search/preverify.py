"""The vote before full verification (after COLMAP's vote-and-verify, Schönberger, Price,
Sattler, Frahm & Pollefeys, ACCV 2016): the ranking's Hamming-passing votes already carry
their angle and scale differences (`weak_geometry.GeometricVotes`), so each of a long list of
candidates can be given, at the cost of a histogram, the number of its matches that agree
on one similarity transform. Only candidates with enough such matches go on to descriptor
matching and the robust fit; the others keep their bag-of-words place, unverified.

The rule is `passes_vote`: explicit, so that a later check (edges, say) can take back the
candidates it skipped (`Query.skipped`). Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PreverifyOptions:
    """The pre-verification vote of a long candidate list."""

    # Bag-of-words candidates voted on (0: no vote, the first `shortlist` are verified).
    candidates: int = 0
    # Weakly consistent matches a candidate needs to be verified in full.
    min_votes: int = 5

    def __post_init__(self) -> None:
        if self.candidates < 0 or self.min_votes < 0:
            raise ValueError("candidates and min_votes must be non-negative")


def passes_vote(consistent: np.ndarray, options: PreverifyOptions) -> np.ndarray:
    """`(K,) bool`: which candidates, of `(K,)` weakly consistent match counts, are verified
    in full."""
    return np.asarray(consistent) >= options.min_votes
