"""The survey behind hubness damping (`viewfinder.service.search.hubness`): after `prepare`
froze a weighting, a sample of the collection's own images is ranked against every image,
and each image's best scores give its hub factor.

One index is one view; a sharded index gives one view per shard, and every sampled query
is ranked on all of them under the population summed over the shards, so that each shard
finds the scores one index holding every image would give (and the same factors).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, ExitStack
from dataclasses import replace
from typing import Protocol

import numpy as np

from viewfinder.indexer.progress import progress_bar
from viewfinder.service.search.hamming_scoring import Population
from viewfinder.service.search.hubness import (
    HubnessOptions,
    NeighbourScores,
    hub_factors,
    median_hubness,
    sample_ids,
)
from viewfinder.service.search.index_view import IndexView
from viewfinder.service.search.query_terms import IndexedFeatures
from viewfinder.service.search.scoring import ScoringOptions


class _FactorStore(Protocol):
    def store_hub_factors(self, factors: np.ndarray) -> None: ...


class SurveyedIndex(Protocol):
    """One index of those surveyed together (`VisualIndex`, a shard of a `ShardedIndex`)."""

    store: _FactorStore

    def view(self) -> AbstractContextManager[IndexView]: ...

    def live_image_ids(self) -> set[str]: ...


def survey_indexes(
    indexes: Sequence[SurveyedIndex],
    owner: Callable[[str], int],
    options: HubnessOptions,
    progress: bool = False,
) -> None:
    """Survey `indexes` together (one index, or every shard of a sharded one, `owner(id)`
    the position of the index that holds image `id`) and store each one's hub factors;
    nothing when the collection is too small for `options` (`HubnessOptions.surveys`)."""
    if not options.sample:
        return
    ids = set().union(*(index.live_image_ids() for index in indexes))
    size = options.sample_size(len(ids))
    if not size:
        return
    with ExitStack() as stack:
        views = [stack.enter_context(index.view()) for index in indexes]
        sample = []
        for image_id in sample_ids(ids, size):
            at = owner(image_id)
            record = views[at].image(image_id)
            if record is not None:
                sample.append((at, record.pk))
        factors = survey_hub_factors(views, sample, options, progress=progress)
    for index, own in zip(indexes, factors, strict=True):
        index.store.store_hub_factors(own)


def survey_hub_factors(
    views: Sequence[IndexView],
    sample: Sequence[tuple[int, int]],
    options: HubnessOptions,
    scoring: ScoringOptions = ScoringOptions(),
    progress: bool = False,
) -> list[np.ndarray]:
    """Each view's hub factors `(P_v,) float32` by its pks (see `hubness`), from the
    `sample` of `(view, pk)` images ranked as queries against every view with `scoring`
    (whose own hub damping is left out: the factors are measured on undamped scores)."""
    scoring = replace(scoring, hubness=False)
    best = [NeighbourScores(view.snapshot.alive.size, options.neighbours) for view in views]
    bar = progress_bar(total=len(sample), desc="hubness", unit="q", enabled=progress)
    for owner, pk in sample:
        stored = views[owner].reader.keypoints([pk]).get(pk)
        bar.update(1)
        if stored is None:
            continue
        query = views[owner].explicit(IndexedFeatures.every(pk, stored[1]))
        pending = [view.start_ranking(query, scoring) for view in views]
        total = Population.summed([p.population() for p in pending])
        for v, (ranking, view_best) in enumerate(zip(pending, best, strict=True)):
            view_best.add(ranking.all_scores(total), pk if v == owner else None)
    bar.close()
    hubness = [b.hubness() for b in best]
    median = median_hubness(hubness)
    return [hub_factors(h, median, options.strength) for h in hubness]
