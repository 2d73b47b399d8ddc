"""The vote before full verification (after COLMAP's vote-and-verify, Schönberger, Price,
Sattler, Frahm & Pollefeys, ACCV 2016): the ranking's Hamming-passing votes already carry
their angle and scale differences (`weak_geometry.GeometricVotes`), so each of a long list of
candidates can be given, at the cost of a histogram, the number of its matches that agree
on one similarity transform. The first few candidates go on to descriptor matching and the
robust fit as they are; past them, only those with enough such matches do, and the others
keep their bag-of-words place, unverified.

The rule is `passes_vote`: explicit, so that a later check (edges, say) can take back the
candidates it skipped (`Query.skipped`). When the candidates verified confirm none, the
ranking is unsure (`unsure`): a true match outranked by hundreds of photos of text and
repeated patterns, with too few Hamming-passing votes left to pass the vote, is then still
found by verifying the unverified candidates of a longer list (`fallback`) in bag-of-words
order. A query whose object the index holds seldom pays for it; one whose object it lacks
always does. Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PreverifyOptions:
    """The pre-verification vote of a long candidate list."""

    # Bag-of-words candidates voted on (0: no vote, the first `shortlist` are verified).
    candidates: int = 500
    # The first this many candidates are verified in full with only `head_votes` votes.
    head: int = 100
    # Weakly consistent matches a candidate past the head needs to be verified in full
    # (counted over every word a query feature is assigned to: multiple assignment's votes
    # too).
    min_votes: int = 12
    # When no candidate verified has `min_inliers` inliers (`unsure`), the unverified ones
    # among the first this many are verified too, in bag-of-words order (0: never).
    fallback: int = 2000
    # Weakly consistent matches a candidate of the head needs to be verified in full (0:
    # every candidate of the head is).
    head_votes: int = 1

    def __post_init__(self) -> None:
        if min(self.candidates, self.head, self.min_votes, self.fallback, self.head_votes) < 0:
            raise ValueError(
                "candidates, head, min_votes, fallback and head_votes must be non-negative"
            )


def passes_vote(consistent: np.ndarray, options: PreverifyOptions) -> np.ndarray:
    """`(K,) bool`: which candidates, in bag-of-words order with `(K,)` weakly consistent
    match counts, are verified in full: those of the first `options.head` with at least
    `options.head_votes`, and the others with at least `options.min_votes`."""
    consistent = np.asarray(consistent)
    head = (np.arange(consistent.size) < options.head) & (consistent >= options.head_votes)
    return head | (consistent >= options.min_votes)


def unsure(num_inliers: np.ndarray, min_inliers: int) -> bool:
    """Whether verification left the ranking unsure: none of the `(K,)` inlier counts of
    the candidates verified reaches `min_inliers` (also when none was verified)."""
    return not bool(np.any(np.asarray(num_inliers) >= min_inliers))
