"""The query pipeline, one object per query: features → words → bag-of-words ranking →
metadata filter → shortlist → (the vote before verification) → tentative matches → spatial
verification → (the fallback of an unsure ranking) → (edge verification) → (query
expansion) → re-ranked hits.

A `Query` holds everything one query reads and has computed, and its methods are the
stages: `rank`, `shortlist`, `preverify`, `verify`, `fallback`, `chamfer`, `expand` and
`hits`; `run` runs them in order.
It reads one consistent state of the images it searches through a `SearchView`
(`viewfinder.service.search.index_view`): an `IndexView` of one index (one read
transaction and the matching in-memory snapshot, with the vocabulary tree and the
weighting), which `VisualIndex.search` supplies, or a sharded index's view, whose stages
fan out to the shards. `Query.for_features` starts from an
upload's features, `Query.for_indexed_image` from what the index stores of an image
already in it (see `viewfinder.service.search.query_terms`).
"""

from __future__ import annotations

import time
from concurrent.futures import Executor
from dataclasses import dataclass, replace

import numpy as np

from viewfinder.indexer.features import Features
from viewfinder.indexer.keypoint_geometry import geometry_codes
from viewfinder.indexer.thread_limits import SharedOneThread
from viewfinder.service.search.candidates import VerifyPlan
from viewfinder.service.search.edge_candidates import EdgePlan
from viewfinder.service.search.edge_stage import EdgeStage
from viewfinder.service.search.edge_verification import ChamferMode, EdgeRequest
from viewfinder.service.search.expansion import expansion_hits, features_in_view
from viewfinder.service.search.hits import Hit, SearchResult, make_hit, order_candidates
from viewfinder.service.search.index_view import SearchView
from viewfinder.service.search.preverify import passes_vote, unsure
from viewfinder.service.search.query_options import MatchingMode, SearchOptions
from viewfinder.service.search.query_terms import IndexedFeatures, QueryTerms, features_terms
from viewfinder.service.search.ranking import RankingQuery
from viewfinder.service.search.region import Roi
from viewfinder.service.search.scoring import Ranking
from viewfinder.service.search.verification import MAX_INLIER_PAIRS, Verification, VerifyMode
from viewfinder.storage.catalogue import ImageRecord

__all__ = [
    "AFTER_EXTRACTION",
    "OPTIONAL_STAGES",
    "STAGES",
    "ChamferMode",
    "Hit",
    "MatchingMode",
    "Query",
    "SearchOptions",
    "SearchResult",
    "order_candidates",
]

#: The stages of a query's `SearchResult.timing_ms`, in order (ms): extraction (`load` for
#: an indexed image), quantisation, ranking, the vote before verification, edge
#: verification and query expansion (only when they run), verification and their total.
#: Eval reports and the HTTP metrics use these names.
STAGES = (
    "decode_extract",
    "quantize",
    "rank",
    "preverify",
    "verify",
    "chamfer",
    "expand",
    "total",
)
#: The stages that run only with some options (`chamfer` only when a candidate is checked).
OPTIONAL_STAGES = ("preverify", "chamfer", "expand")
#: The stages after extraction: what a query costs once its features are known.
AFTER_EXTRACTION = tuple(s for s in STAGES if s not in ("decode_extract", "total"))


#: A query's matrix products are small (tens of query rows against a cell's codes), so BLAS
#: threads only add their start-up and spinning to every product and contend with the
#: verification threads and other queries for the same cores. Queries run inside
#: `single_threaded_blas()`.
single_threaded_blas = SharedOneThread("blas")


@dataclass(frozen=True)
class Shortlist:
    """Candidates in bag-of-words order: internal pks `(K,) int64` and their bag-of-words
    scores `(K,) float64`."""

    pks: np.ndarray
    bow: np.ndarray

    def inliers(self, found: dict[int, Verification], weak: bool = False) -> np.ndarray:
        """`(K,) int64`: each candidate's inliers in `found` (its `weak_inliers` when
        `weak`), 0 when it was not verified."""

        def count(result: Verification) -> int:
            return result.weak_inliers if weak else result.num_inliers

        return np.array(
            [count(found[pk]) if pk in found else 0 for pk in self.pks.tolist()], np.int64
        )


class Query:
    """One query against one `SearchView`: its quantised `terms`, its `options`, and what
    its stages have read and found so far (image records, verifications, timings).

    `executor`, when given, verifies candidates in parallel; images of pk in `exclude` are
    never hits. `grey` `(h, w) uint8`, the query's picture at `grey_scale` of its pixels,
    lets its edges verify candidates (`SearchOptions.chamfer`; without it only keypoints
    do, as for a query by an indexed image). Use `for_features` or `for_indexed_image`,
    then `run`.
    """

    def __init__(
        self,
        view: SearchView,
        terms: QueryTerms,
        options: SearchOptions,
        executor: Executor | None = None,
        exclude: frozenset[int] = frozenset(),
        grey: np.ndarray | None = None,
        grey_scale: float = 1.0,
    ) -> None:
        self.view = view
        self.terms = terms
        self.options = options
        self.executor = executor
        self.exclude = exclude
        self.timing: dict[str, float] = {}
        self.records: dict[int, ImageRecord] = {}  # by pk, of the candidates read
        self.sizes: dict[int, tuple[int, int]] = {}  # (width, height) px, by pk
        self.found: dict[int, Verification] = {}  # by pk, every candidate verified
        self.skipped: set[int] = set()  # candidates the vote kept from full verification
        self.votes: dict[int, int] = {}  # their weakly consistent votes, by pk
        verifying = options.verify is not VerifyMode.NONE
        self.edge_stage: EdgeStage | None = None
        if verifying and options.chamfer is not ChamferMode.OFF and grey is not None:
            self.edge_stage = EdgeStage(
                options.chamfer, options.edges, options.min_inliers, grey, grey_scale, terms.view
            )
        self.length = max(options.top_k, options.shortlist if verifying else options.top_k)
        if verifying:
            vote = options.preverify
            self.length = max(self.length, vote.candidates, vote.fallback)
        pool = max(self.length, options.filter_pool) if options.metadata_filter else self.length
        self.pool = pool + len(exclude)  # candidates ranked, before the filter
        if terms.own_pk is None:
            self.ranking_query = RankingQuery(
                terms.ranking_words, terms.ranking_signatures, (), terms.ranking_geometry
            )
        else:  # an indexed image: its words and signatures are its postings'
            own = IndexedFeatures.every(terms.own_pk, terms.words)
            self.ranking_query = RankingQuery(np.zeros(0, np.int32), None, (own,))

    @classmethod
    def for_features(
        cls,
        view: SearchView,
        features: Features,
        options: SearchOptions,
        roi: Roi | None = None,
        extract_ms: float = 0.0,
        executor: Executor | None = None,
    ) -> Query:
        """The query of an upload's `features` (those inside `roi`, when given), quantised
        here; `extract_ms` is the time its decoding and extraction took."""
        if roi is not None:
            features = features.within(roi)
        t = time.perf_counter()
        tree, scoring = view.tree, options.scoring
        words = tree.quantize(features.descriptors)
        signatures = tree.signatures(features.descriptors, words) if scoring.hamming else None
        extra_words = extra_signatures = extra_geometry = None
        geometry = geometry_codes(features.keypoints) if scoring.weak_geometry else None
        if scoring.multiple_assignment > 1 and scoring.hamming:
            feature, extra_words = tree.nearby_words(
                features.descriptors, words, scoring.multiple_assignment, scoring.assignment_ratio
            )
            extra_geometry = geometry[feature] if geometry is not None else None
            extra_descriptors = np.take(features.descriptors, feature, axis=0)
            extra_signatures = tree.signatures(extra_descriptors, extra_words)
        quantize_ms = (time.perf_counter() - t) * 1e3
        terms = features_terms(features, words, signatures, extra_words, extra_signatures, roi)
        terms = replace(terms, geometry=geometry, extra_geometry=extra_geometry)
        query = cls(
            view, terms, options, executor, grey=features.grey, grey_scale=features.grey_scale
        )
        query.timing.update(decode_extract=extract_ms, quantize=quantize_ms)
        return query

    @classmethod
    def for_indexed_image(
        cls,
        view: SearchView,
        image_id: str,
        max_side: int,
        options: SearchOptions,
        exclude_self: bool = True,
        executor: Executor | None = None,
    ) -> Query | None:
        """The query of the live indexed image `image_id`, from what the index stores of it
        (`indexed_image_terms`; `max_side` is the index's `DecodeOptions.max_side`); the
        image itself is left out of the hits when `exclude_self`. None when it is not
        indexed."""
        t = time.perf_counter()
        record = view.image(image_id)
        if record is None:
            return None
        terms = view.image_terms(record, max_side)
        if terms is None:
            return None
        exclude = frozenset({record.pk}) if exclude_self else frozenset()
        query = cls(view, terms, options, executor, exclude)
        query.timing["load"] = (time.perf_counter() - t) * 1e3
        return query

    # -- the stages ----------------------------------------------------------------------
    def rank(self, extra: tuple[IndexedFeatures, ...] = ()) -> Ranking:
        """The bag-of-words ranking of the query, with the `extra` features of indexed
        images (query expansion) joining it."""
        query = self.ranking_query
        if extra:
            query = replace(query, indexed=(*query.indexed, *extra))
        return self.view.rank(query, self.pool, self.options.scoring)

    def shortlist(self, ranking: Ranking) -> Shortlist:
        """The best shortlist-length candidates of `ranking` that pass the metadata filter
        and are not excluded. With a filter, all their records are read at once here (the
        filter needs them); otherwise only those of the candidates verified and of the hits
        are, when they are needed (`read_records`)."""
        options = self.options
        pks, bow = ranking.pks, ranking.scores
        if options.metadata_filter:
            self.read_records(pks)
        if self.exclude or options.metadata_filter:
            keep = np.array([self._eligible(int(pk)) for pk in pks], bool)
            pks, bow = pks[keep][: self.length], bow[keep][: self.length]
        return Shortlist(pks, bow)

    def read_records(self, pks: np.ndarray | list[int]) -> None:
        """Read the records of the live images among `pks` not read yet, in one query."""
        unread = [int(pk) for pk in pks if int(pk) not in self.records]
        if unread:
            self.records.update(self.view.records(unread))

    def read_sizes(self, pks: np.ndarray | list[int]) -> None:
        """Read the sizes of the live images among `pks` not known yet (from their records
        when they are read, otherwise in one query of the sizes alone: all that
        verification needs of a candidate)."""
        unread = [int(pk) for pk in pks if int(pk) not in self.sizes]
        known = [self.records[pk] for pk in unread if pk in self.records]
        self.sizes.update({r.pk: (r.width, r.height) for r in known})
        unread = [pk for pk in unread if pk not in self.sizes]
        if unread:
            self.sizes.update(self.view.sizes(unread))

    def _eligible(self, pk: int) -> bool:
        if pk in self.exclude:
            return False
        if not self.options.metadata_filter:
            return True
        record = self.records.get(pk)
        return record is not None and self.options.metadata_filter.matches(record.metadata)

    def preverify(self, ranking: Ranking, candidates: Shortlist) -> np.ndarray:
        """The candidates to verify in full: of the first `options.preverify.candidates`,
        those that pass the vote (`preverify.passes_vote`), the others added to `skipped`;
        the first `options.shortlist`, as without the vote, when the ranking has no votes
        with their geometry."""
        options = self.options
        if ranking.votes is None:
            return candidates.pks[: options.shortlist]
        listed = candidates.pks[: options.preverify.candidates]
        counts = ranking.votes.counts_of(listed)
        passing = passes_vote(counts, options.preverify)
        self.skipped.update(int(pk) for pk in listed[~passing])
        self.votes.update(zip(listed[~passing].tolist(), counts[~passing].tolist(), strict=True))
        return listed[passing]

    def verify(self, pks: np.ndarray) -> None:
        """Verify the candidates `pks` (those of live images), adding their verifications
        to `found`."""
        options = self.options
        self.read_sizes(pks)
        candidates = [int(pk) for pk in pks if int(pk) in self.sizes]
        if not candidates:
            return
        by_codes = options.matching is MatchingMode.DESCRIPTORS
        sized = [(pk, self.sizes[pk]) for pk in candidates]
        pairs = MAX_INLIER_PAIRS if options.return_matches else 0
        plan = VerifyPlan(options.verify, options.verification, options.top_k, pairs)
        self.found.update(self.view.verify(self.terms, sized, by_codes, plan, self.executor))

    def chamfer(self, candidates: Shortlist) -> None:
        """Edge verification (`edge_stage`): the candidates to confirm and to rescue among
        `candidates` that were not checked yet, checked against the query's edges."""
        stage = self.edge_stage
        if stage is None:
            return
        confirm = stage.to_confirm(candidates.pks, self.found)
        votes = {pk: n for pk, n in self.votes.items() if pk in self.skipped}
        pool = stage.to_rescue(candidates.pks, self.found, votes)
        options = self.options
        by_codes = options.matching is MatchingMode.DESCRIPTORS
        plan = EdgePlan(options.edges, options.verification)
        rescue: list[int] = []
        if pool:
            self.read_sizes(pool)
            sized = [(pk, self.sizes[pk]) for pk in pool if pk in self.sizes]
            peaks = self.view.pose_peaks(self.terms, sized, by_codes, plan)
            rescue = stage.fullest([pk for pk, _ in sized], peaks)
        if not confirm and not rescue:
            return
        self.read_sizes(confirm)
        requests = [
            EdgeRequest(pk, self.sizes[pk], self.found[pk].query_from_db) for pk in confirm
        ] + [EdgeRequest(pk, self.sizes[pk]) for pk in rescue]
        found = self.view.check_edges(
            self.terms, stage.query_edges(), requests, by_codes, plan, self.executor
        )
        stage.add(found, confirm, rescue)

    def verified(self, pk: int) -> bool:
        """Whether candidate `pk` is verified, by its keypoints or its edges."""
        found = self.found.get(pk)
        if self.edge_stage is not None:
            return self.edge_stage.verified_by(pk, found) is not None
        return found is not None and found.num_inliers >= self.options.min_inliers

    def ranked_inliers(self, candidates: Shortlist) -> np.ndarray:
        """`(K,) int64`: the inliers each candidate ranks with (its keypoint inliers, or
        the rule of `edge_stage` for those its edges decided)."""
        inliers = candidates.inliers(self.found)
        if self.edge_stage is None:
            return inliers
        return self.edge_stage.ranked_inliers(candidates.pks, inliers, self.found)

    def fallback(self, candidates: Shortlist) -> np.ndarray:
        """The candidates to verify when verification left the ranking unsure
        (`preverify.unsure`): the unverified among the first `options.preverify.fallback`,
        in bag-of-words order; they leave `skipped`."""
        listed = candidates.pks[: self.options.preverify.fallback].tolist()
        rest = np.array([pk for pk in listed if pk not in self.found], np.int64)
        self.skipped.difference_update(rest.tolist())
        return rest

    def expand(self, first: Shortlist) -> Shortlist:
        """Average query expansion (`viewfinder.service.search.expansion`): rank again with
        the features of the best hits of `first` verified by keypoints added, verify the new
        shortlist's unverified candidates; verified hits of `first` that the new ranking left
        out stay candidates. `first` itself when no hit is verified by keypoints."""
        options = self.options
        by_keypoints = first.inliers(self.found)
        if self.edge_stage is not None:  # a hit that failed its confirmation is no source
            by_keypoints = np.minimum(by_keypoints, self.ranked_inliers(first))
        sources = expansion_hits(by_keypoints, options.min_inliers, options.expansion.hits)
        if not sources.size:
            return first
        extra = self._expansion_features([int(first.pks[i]) for i in sources])
        expanded = self.shortlist(self.rank(extra))
        new = np.array(
            [pk for pk in expanded.pks[: options.shortlist].tolist() if pk not in self.found],
            np.int64,
        )
        self.verify(new)
        kept = set(expanded.pks.tolist())
        left_out = np.array(
            [i for i, pk in enumerate(first.pks.tolist()) if pk not in kept and self.verified(pk)],
            np.int64,
        )
        return Shortlist(
            np.r_[expanded.pks, first.pks[left_out]], np.r_[expanded.bow, first.bow[left_out]]
        )

    def _expansion_features(self, pks: list[int]) -> tuple[IndexedFeatures, ...]:
        """The features of the verified hits `pks` that their transforms (query_from_db) map
        inside the part of the query searched."""
        stored = self.view.keypoints(pks)
        out = []
        for pk in pks:
            transform = self.found[pk].query_from_db if pk in self.found else None
            if pk not in stored or transform is None or pk == self.terms.own_pk:
                continue
            geometry, words = stored[pk]
            keep = features_in_view(
                geometry, transform, self.terms.view, self.options.expansion.margin
            )
            if keep.size:
                out.append(IndexedFeatures(pk, words, keep, geometry[:, :2], transform))
        return tuple(out)

    def hits(self, candidates: Shortlist) -> list[Hit]:
        """The hits: `candidates` re-ranked by inliers (`order_candidates`), the best
        `options.top_k` (verified ones only with `options.verified_only`)."""
        options = self.options
        ranked = self.ranked_inliers(candidates)
        weak = candidates.inliers(self.found, weak=True)
        stage = self.edge_stage
        tiebreaks = candidates.bow
        if stage is not None:
            tiebreaks = stage.tiebreaks(candidates.pks, candidates.bow, self.found)
        order, score = order_candidates(tiebreaks, ranked, options.min_inliers, weak)
        if options.verified_only:  # the hits are among the verified candidates
            self.read_records([pk for pk in candidates.pks.tolist() if self.verified(pk)])
        else:
            self.read_records(candidates.pks[order[: options.top_k]])
        hits = []
        for i in order if options.verified_only else order[: options.top_k]:
            pk = int(candidates.pks[i])
            if pk not in self.records:
                continue
            found = self.found.get(pk)
            if stage is not None:
                verified_by = stage.verified_by(pk, found)
            else:
                verified_by = "keypoints" if ranked[i] >= options.min_inliers else None
            checked = stage.checks.get(pk) if stage is not None else None
            hit = make_hit(
                self.records[pk],
                float(score[i]),
                float(candidates.bow[i]),
                found,
                checked,
                verified_by,
            )
            if hit.verified or not options.verified_only:
                hits.append(hit)
        return hits[: options.top_k]

    def run(self) -> SearchResult:
        """Every stage in order; the result with the time of each (`STAGES`)."""
        with single_threaded_blas():
            return self._run()

    def _timed_chamfer(self, candidates: Shortlist) -> None:
        """`chamfer`, its time added to the `chamfer` stage when it checked a candidate."""
        if self.edge_stage is None:
            return
        t = time.perf_counter()
        checked = len(self.edge_stage.checks)
        self.chamfer(candidates)
        if len(self.edge_stage.checks) > checked:
            elapsed = (time.perf_counter() - t) * 1e3
            self.timing["chamfer"] = self.timing.get("chamfer", 0.0) + elapsed

    def _run(self) -> SearchResult:
        options, timing = self.options, self.timing
        verifying = options.verify is not VerifyMode.NONE
        t = time.perf_counter()
        ranking = self.rank()
        timing["rank"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        candidates = self.shortlist(ranking)
        to_verify = candidates.pks[: options.shortlist]
        if verifying and options.preverify.candidates:
            vote = time.perf_counter()
            to_verify = self.preverify(ranking, candidates)
            timing["preverify"] = (time.perf_counter() - vote) * 1e3
            t += time.perf_counter() - vote  # the vote's time is not verification's
        if verifying:
            self.verify(to_verify)
            if options.preverify.fallback and unsure(
                candidates.inliers(self.found), options.min_inliers
            ):
                self.verify(self.fallback(candidates))
        timing["verify"] = (time.perf_counter() - t) * 1e3
        self._timed_chamfer(candidates)
        if verifying and options.expand:
            t = time.perf_counter()
            candidates = self.expand(candidates)
            timing["expand"] = (time.perf_counter() - t) * 1e3
            self._timed_chamfer(candidates)
        hits = self.hits(candidates)
        timing["total"] = sum(timing.values())
        terms = self.terms
        return SearchResult(hits, timing, terms.num_features, terms.width, terms.height)
