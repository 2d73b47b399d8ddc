"""The chamfer stage of a query (`SearchOptions.chamfer`): which candidates the edges are
asked about, what they answered, and how that changes which hits are verified and where
they rank.

- **rescue** (`rescue`, `all`): while fewer than `EdgeOptions.rescue_below` hits are
  verified by keypoints, the candidates whose keypoint verification failed with at least
  `RescueOptions.min_matches` tentative matches, and those the vote before verification
  skipped with as many weakly consistent votes (`preverify.passes_vote`, `Query.skipped`):
  the `rescue_pool` with most matches (then in bag-of-words order) have the fullest bin of
  their pose histogram measured (`hough.pose_peak`), and the `rescue_candidates` with the
  fullest bins (ties as in the pool) get the poses their matches suggest tested against
  the edges. A query chooses its pool once, after verification and the fallback. A
  rescued candidate whose best pose passes `chamfer.edge_test` is verified by its edges
  when its edge score is also within `rival_margin` of the best rescued score of the query.
  Hits verified by their edges alone are no sources of query expansion (their features
  are too few to matter, and their pose is not a keypoint model).
- **confirm** (`confirm`, `all`): a hit verified by fewer than `confirm_below` keypoint
  inliers takes the edge test at its keypoint pose.

The rule that ranks them (`ranked_inliers`, `tiebreaks`, then `hits.order_candidates`): a
hit verified by its edges alone counts as `min_inliers` inliers and, among its equals, by
its edge score instead of its bag-of-words score (its score is `min_inliers + edge score`:
below every hit with more keypoint inliers, above every unverified candidate, those whose
model was too weak to verify included); a hit that fails its confirmation counts 0
(unverified, and with no weak inliers, since its keypoint model was accepted: it ranks
among the candidates with no model, by its bag-of-words score); every other candidate
keeps its keypoint inliers, and an unverified one its weak inliers
(`Verification.weak_inliers`), which order the unverified before their bag-of-words score
whether or not a rescue checked them.

The query's edges (`chamfer.query_edges`) are found once, on the first check a query
needs, and only then.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from viewfinder.service.search.chamfer import QueryEdges, query_edges
from viewfinder.service.search.edge_verification import ChamferMode, EdgeCheck, EdgeOptions
from viewfinder.service.search.verification import Verification

#: Where each mode acts.
RESCUES = (ChamferMode.RESCUE, ChamferMode.ALL)
CONFIRMS = (ChamferMode.CONFIRM, ChamferMode.ALL)


class EdgeStage:
    """The chamfer stage of one query in `mode` with `options`, hits verified with
    `min_inliers`; the query's picture `grey` `(h, w) uint8` at `grey_scale` of its pixels
    and `frame`, the part searched (query px)."""

    def __init__(
        self,
        mode: ChamferMode,
        options: EdgeOptions,
        min_inliers: int,
        grey: np.ndarray,
        grey_scale: float,
        frame: tuple[float, float, float, float],
    ) -> None:
        self.mode = mode
        self.options = options
        self.min_inliers = min_inliers
        self.grey = grey
        self.grey_scale = grey_scale
        self.frame = frame
        self.checks: dict[int, EdgeCheck] = {}  # by pk, every candidate checked
        self.rescued: set[int] = set()  # the candidates checked for a rescue
        self.pooled = False  # a rescue pool was chosen (once per query: `to_rescue`)
        self._edges: QueryEdges | None = None

    def query_edges(self) -> QueryEdges:
        """The query's edges, found on the first call."""
        if self._edges is None:
            self._edges = query_edges(self.grey, self.grey_scale, self.frame, self.options.chamfer)
        return self._edges

    def to_confirm(self, pks: np.ndarray, found: Mapping[int, Verification]) -> list[int]:
        """The candidates among `pks` (bag-of-words order) whose keypoint verification
        needs confirming and has not been checked."""
        if self.mode not in CONFIRMS:
            return []
        return [
            pk
            for pk in pks.tolist()
            if pk in found
            and pk not in self.checks
            and self.min_inliers <= found[pk].num_inliers < self.options.confirm_below
        ]

    def to_rescue(
        self, pks: np.ndarray, found: Mapping[int, Verification], votes: Mapping[int, int]
    ) -> list[int]:
        """The candidates among `pks` (bag-of-words order) to rescue (see the module
        docstring): `found` are the keypoint verifications, `votes` the weakly consistent
        votes of the candidates the vote skipped. A query chooses its pool once: a later
        call (after query expansion) gives none."""
        if self.mode not in RESCUES or self.pooled:
            return []
        listed = pks.tolist()
        verified = sum(
            1 for pk in listed if pk in found and found[pk].num_inliers >= self.min_inliers
        )
        if verified >= self.options.rescue_below:
            return []
        least = self.options.rescue.min_matches
        pool = []
        for position, pk in enumerate(listed):
            if pk in self.checks:
                continue
            if pk in found:
                count = (
                    int(found[pk].inliers.size) if found[pk].num_inliers < self.min_inliers else 0
                )
            else:
                count = int(votes.get(pk, 0))
            if count >= least:
                pool.append((-count, position, pk))
        self.pooled = bool(pool)
        return [pk for _, _, pk in sorted(pool)[: self.options.rescue_pool]]

    def fullest(self, pool: list[int], peaks: Mapping[int, int]) -> list[int]:
        """Of the rescue `pool` (`to_rescue`'s order), the `rescue_candidates` whose fullest
        pose bins `peaks` (by pk; 0 when absent) hold most matches, at least `min_matches`."""
        least = self.options.rescue.min_matches
        ranked = sorted(
            (-peaks.get(pk, 0), position, pk)
            for position, pk in enumerate(pool)
            if peaks.get(pk, 0) >= least
        )
        return [pk for _, _, pk in ranked[: self.options.rescue_candidates]]

    def add(
        self, checks: Mapping[int, EdgeCheck], confirmed: list[int], rescued: list[int]
    ) -> None:
        """Record the `checks` of the candidates asked to be `confirmed` and `rescued` (a
        candidate not answered, as of a shard that did not, counts as not verified by its
        edges)."""
        for pk in [*confirmed, *rescued]:
            self.checks[pk] = checks.get(pk, EdgeCheck.none())
        self.rescued.update(rescued)

    def _best_rescue(self) -> float:
        """The best edge score of the rescued candidates that passed the edge test."""
        scores = [
            self.checks[pk].verdict.score  # type: ignore[union-attr]
            for pk in self.rescued
            if self.checks[pk].verified
        ]
        return max(scores, default=0.0)

    def verified_by(self, pk: int, found: Verification | None) -> str | None:
        """How candidate `pk` is verified: "keypoints", "edges", "both" or None."""
        by_keypoints = found is not None and found.num_inliers >= self.min_inliers
        check = self.checks.get(pk)
        if check is None:
            return "keypoints" if by_keypoints else None
        if by_keypoints:
            return "both" if check.verified else None
        if not check.verified or check.verdict is None:
            return None
        rivals = self._best_rescue() - self.options.rival_margin
        return "edges" if check.verdict.score >= rivals else None

    def ranked_inliers(
        self, pks: np.ndarray, num_inliers: np.ndarray, found: Mapping[int, Verification]
    ) -> np.ndarray:
        """`(K,) int64`: the inliers each candidate of `pks` ranks with (module docstring),
        from their keypoint inliers `num_inliers` `(K,)`."""
        out = np.array(num_inliers, np.int64, copy=True)
        for i, pk in enumerate(pks.tolist()):
            if pk not in self.checks:
                continue
            how = self.verified_by(pk, found.get(pk))
            if how is None:
                out[i] = 0
            elif how == "edges":
                out[i] = self.min_inliers
        return out

    def tiebreaks(
        self, pks: np.ndarray, bow: np.ndarray, found: Mapping[int, Verification]
    ) -> np.ndarray:
        """`(K,) float64`: what orders the candidates of `pks` of equal ranked inliers (and
        is added to them in their score): the bag-of-words scores `bow` `(K,)`, the edge
        score for a hit verified by its edges alone."""
        out = np.array(bow, np.float64, copy=True)
        for i, pk in enumerate(pks.tolist()):
            if pk in self.rescued and self.verified_by(pk, found.get(pk)) == "edges":
                out[i] = self.checks[pk].verdict.score  # type: ignore[union-attr]
        return out
