"""Compiled kernels of Hamming-embedding scoring (`hamming_scoring`): the XOR and popcount
of every (query feature, database occurrence) pair of a word, the Hamming threshold,
database-side and intra-image burstiness, the accumulation of the votes per posting
and per image and the selection of the live images' votes with their geometry, in loops
over the postings compiled by numba (`nogil`, so that verification or fan-out threads run
beside them) instead of a dozen numpy passes.

The contract is `hamming_scoring._HammingVoter`'s numpy path, exactly: the same passing
pairs and votes, each by the same floating operations in the same order (a posting's
weight is its tf-idf share plus its votes level by level, a level's votes of one posting
summed as `np.add.reduceat` sums them, then divided by √n; each image's postings added in
posting order, as `np.bincount` adds them): the scores are the numpy path's bit for bit
under numpy 2's pairwise summation, and differ by reassociation at most under another.

`enabled()` tells whether `hamming_scoring` uses these kernels: numba must be importable
and the environment variable `VIEWFINDER_KERNEL` must not be `numpy` (which forces the
numpy path, for comparison). Compiled code is cached on disk beside this module (numba's
`cache=True`; `NUMBA_CACHE_DIR` moves it): only the first process after an install
compiles. Pure: arrays in, arrays out.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from viewfinder.indexer.weighting import WeightingOptions, term_weights
from viewfinder.service.search.scoring import DatabaseBurstiness, ScoringOptions

try:
    from numba import njit, types
    from numba.extending import intrinsic
except ImportError:  # `hamming_scoring` falls back to its numpy path
    njit = None


#: Set to `numpy` to force the numpy paths (as `storage.elias_fano` reads it too).
KERNEL_VARIABLE = "VIEWFINDER_KERNEL"

_DATABASE = {DatabaseBurstiness.NONE: 0, DatabaseBurstiness.SQRT: 1, DatabaseBurstiness.BEST: 2}
_SQRT, _BEST = 1, 2


def enabled() -> bool:
    """Whether numba is importable and `VIEWFINDER_KERNEL` does not ask for numpy."""
    return njit is not None and os.environ.get(KERNEL_VARIABLE, "").lower() != "numpy"


if njit is not None:
    #: How the project's kernels are compiled (here and in `descriptor_matching`): cached
    #: on disk, releasing the GIL; without numba, the plain Python function.
    jit = njit(cache=True, nogil=True)

    @intrinsic
    def _popcount(typingctx, value):
        """The set bits of a `uint64` (LLVM's `ctpop`: one POPCNT instruction)."""

        def codegen(context, builder, signature, args):
            return builder.ctpop(args[0])

        return types.int64(types.uint64), codegen

else:  # the kernels are then defined, as plain Python, but not used

    def jit(function):
        return function

    def _popcount(value):
        return int(value).bit_count()


@dataclass(frozen=True)
class WordTables:
    """The query's side of one scoring pass, by word position `w` in `QueryVector.words`:
    its query features are `features[start[w] : start[w] + count[w]]` `int64` (the `k`-th
    is level `k` of `hamming_scoring`) with their `signatures` `uint64`; `vote` `(W,)` is
    the word's `idf² / ‖q‖`, `vote_of_distance` `(threshold + 1,)` the factor
    `exp(−h²/σ²)`; a posting of tf `t` has the tf-idf share `share[w] · f(t)`."""

    count: np.ndarray
    start: np.ndarray
    features: np.ndarray
    signatures: np.ndarray
    vote: np.ndarray
    vote_of_distance: np.ndarray
    share: np.ndarray


# What `_cast_run` keeps (the images' sums, the votes per feature and posting, or per pair):
# tuples of different lengths, so that numba compiles a loop for each (`len` is a constant).
_SUMS, _POSTINGS, _PAIRS = (), (0,), (0, 0)


class CompiledPass:
    """One query's scoring pass for the kernels: its `tables` and its postings
    `(word_index, tfs, signatures, image_pks)` (as `scoring.PostingArrays`; a negative pk
    is no image), whose runs of one word are found once, for the passes to come."""

    def __init__(
        self, tables: WordTables, postings: tuple[np.ndarray, ...], weighting: WeightingOptions
    ) -> None:
        word_index, tfs, signatures, image_pks = postings
        if not word_index.size == tfs.size == image_pks.size or signatures.size >= 2**31:
            raise ValueError("postings: word_index, tfs, image_pks aligned, under 2³¹ signatures")
        occurrences, largest = _tf_range(tfs)
        if occurrences != signatures.size:
            raise ValueError("postings: one signature per occurrence (Σ tfs), please")
        self.tables, self.postings = tables, postings
        tf_weight = term_weights(np.arange(max(largest, 1) + 1), weighting)  # f(tf) by tf
        self.arrays = (
            tables.count, tables.start, tables.features, tables.signatures, tables.vote,
            tables.vote_of_distance, tables.share, tf_weight,
        )  # fmt: skip
        self.runs: np.ndarray | None = None  # the first posting of each run (and P), by a pass

    def votes(self, options: ScoringOptions, pairs: bool) -> tuple[np.ndarray, ...]:
        """The votes kept as `_HammingVoter.add_votes` keeps them for inter-image
        burstiness, per (query feature, posting) with a passing pair: `(posting (V,) int32`
        ascending, `vote`, `feature (V,) int32)`; or with `pairs`, every passing pair as
        `_keep_pairs` keeps them, in its order (by level, then occurrence): `(posting, vote,
        feature, occurrence (V,) int32, first (V,) bool` (first of its feature and posting)`)`."""
        keep = _PAIRS if pairs else _POSTINGS
        *kept, self.runs = _keep(*self.postings, keep, self.arrays, _rule(options))
        return tuple(kept) if pairs else tuple(kept[:3])

    def scored(self, size: int, options: ScoringOptions) -> np.ndarray:
        """`image_sums` with every vote added to its posting as it is cast, in one pass."""
        return _score(*self.postings, self._runs(), size, self.arrays, _rule(options))

    def _runs(self) -> np.ndarray:
        """The first posting of each run of equal `word_index`, and `P`."""
        if self.runs is None:  # no pass found them
            changes = np.flatnonzero(np.diff(self.postings[0])) + 1
            self.runs = np.r_[0, changes, self.postings[0].size]
        return self.runs

    def image_sums(
        self,
        size: int,
        votes: tuple[np.ndarray, ...] | None = None,
        scale: np.ndarray | None = None,
    ) -> np.ndarray:
        """`(size,) float64`: per image pk, the summed weights of its postings, pks past
        `size` left out. A posting weighs its tf-idf share plus its `votes` (of `votes`
        without pairs), each times the `scale` `(F,)` of its query feature (1 if None)."""
        no_votes = (np.zeros(0, np.int32), np.zeros(0), np.zeros(0, np.int32))
        posting, vote, feature = votes if votes is not None else no_votes
        if scale is None:
            scale = np.ones(int(feature.max(initial=-1)) + 1)
        entries = (posting, vote, feature, np.asarray(scale, np.float64))
        word_index, tfs, _, image_pks = self.postings
        run_start = self._runs()  # and each run's first vote:
        first = np.searchsorted(posting, run_start[:-1].astype(posting.dtype)).astype(np.int64)
        runs = (run_start, first)
        weights = (self.tables.share, self.arrays[7])
        return _image_sums(word_index, tfs, image_pks, runs, size, weights, entries)

    def live_votes(
        self,
        votes: tuple[np.ndarray, ...],
        alive: np.ndarray,
        scale: np.ndarray | None,
        query_codes: np.ndarray,
        db_codes: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The kept pairs `votes` (of `votes` with pairs) of live images (`alive`; pks
        past it are not), in their order: their image pks `int64`, their votes (times the
        `scale` `(F,)` of their query feature, when given), and the angle and scale codes
        of their query feature (`query_codes` `(F,)`) and occurrence (`db_codes`), as
        `_HammingVoter.consistent_votes` selects them."""
        scaled = scale is not None
        factors = np.asarray(scale, np.float64) if scaled else np.zeros(0)
        arrays = (votes[0], votes[1], votes[2], votes[3], self.postings[3])
        return _live_votes(*arrays, alive, scaled, factors, query_codes, db_codes)

    def voted_in(
        self, votes: tuple[np.ndarray, ...], alive: np.ndarray, num_features: int
    ) -> np.ndarray:
        """`(num_features,) int64`: per query feature, its `votes` (of `votes`; with pairs,
        only the `first` of each posting count) whose posting's image is live (`alive`; pks
        past it are not), as `_HammingVoter.voted_in` counts them."""
        first = votes[4] if len(votes) > 4 else np.zeros(0, bool)
        image_pks = self.postings[3]
        return _voted_in(votes[0], votes[2], first, image_pks, alive, num_features)


def _rule(options: ScoringOptions) -> tuple[int, bool, int]:
    database = _DATABASE[DatabaseBurstiness(options.database_burstiness)]
    return int(options.hamming_threshold), bool(options.burstiness), database


# Image pks per tile of the images' sums scored at once: 512 KB of float64, which stay in
# the core's cache while every run of postings adds to them, not one miss per posting.
_TILE = 65536
_PAST = np.int64(2**62)  # the bound of the last tile: whatever the earlier ones left
_ZERO, _ONE = np.int64(0), np.int64(1)


@jit
def _tf_range(tfs):
    """`(Σ tfs, max tfs)`, in one vectorised pass."""
    total, largest = 0, 0
    for p in range(tfs.size):
        total, largest = total + np.int64(tfs[p]), max(largest, np.int64(tfs[p]))
    return total, largest


@jit
def _scratch(tables, rule):
    """Buffers for one posting's pairs (distances, database-side factors, votes) and the
    vote of each distance capped at `threshold + 1` (0 there: a failing pair)."""
    count, tf_weight, fail = tables[0], tables[7], rule[0] + 1
    vote_or_zero = np.zeros(fail + 1)
    m_most = 1  # loops, not numpy calls, here and below: numba compiles them far faster
    for d in range(fail):
        vote_or_zero[d] = tables[5][d]
    for w in range(count.size):
        m_most = max(m_most, count[w])
    return (
        np.empty(tf_weight.size * m_most, np.int64), np.empty(tf_weight.size),
        np.empty(tf_weight.size), vote_or_zero,
    )  # fmt: skip


@jit
def _score(word_index, tfs, signatures, image_pks, runs, size, tables, rule):
    """`CompiledPass.scored`: `(size,)` sums added tile by tile of image pks, each run's
    postings of the tile in turn (`_cast_run`; a run's pks ascend, so that every image
    adds its postings in their order, and whatever a tile leaves goes to the last)."""
    scratch, postings = _scratch(tables, rule), (word_index, tfs, signatures, image_pks)
    ints, no_flags = np.zeros(0, np.int32), np.zeros(0, np.bool_)
    kept = (np.zeros(size), ints, np.zeros(0), ints, ints, no_flags, ints)
    cursor, occurrence = _grown(runs, runs.size - 1), np.zeros(runs.size - 1, np.int64)
    for run in range(1, cursor.size):  # each run's first occurrence
        occurrence[run] = occurrence[run - 1]
        for p in range(runs[run - 1], runs[run]):  # a reduction: vectorised
            occurrence[run] += np.int64(tfs[p])
    tiles = -(-size // _TILE) + 1
    for tile in range(tiles):
        bound = (tile + 1) * _TILE if tile < tiles - 1 else _PAST
        for run in range(cursor.size):
            at = (cursor[run], runs[run + 1], occurrence[run], bound, _ZERO, _ONE)
            state = _cast_run(postings, size, _SUMS, tables, rule, scratch, kept, at)
            cursor[run], occurrence[run] = state[0], state[1]
    return kept[0]


@jit
def _keep(word_index, tfs, signatures, image_pks, keep, tables, rule):
    """`CompiledPass.votes`, and the runs of the postings, found on the way: `(posting,
    vote, feature, occurrence, first, the first posting of each run and P)`. The arrays of
    the votes kept grow between calls of `_cast_run`, never inside its loop (an array
    assigned in a loop costs more there than the pairs)."""
    scratch, postings = _scratch(tables, rule), (word_index, tfs, signatures, image_pks)
    grow = scratch[0].size  # the most votes of one posting
    capacity = word_index.size // 4 + grow
    posting, votes = np.empty(capacity, np.int32), np.empty(capacity)
    feature = np.empty(capacity, np.int32)
    pair = np.empty(capacity if len(keep) == 2 else 0, np.int32)
    first, level = np.empty(pair.size, np.bool_), np.empty(pair.size, np.int32)
    run_start, runs = np.empty(64, np.int64), 0
    # Typed ints, not literals: numba would compile `_cast_run` for those first.
    p, occurrence, used, levels, full = _ZERO, _ZERO, _ZERO, _ONE, False
    while p < word_index.size:
        if full:
            capacity = 2 * capacity + grow
            posting, votes = _grown(posting, capacity), _grown(votes, capacity)
            feature = _grown(feature, capacity)
            if len(keep) == 2:
                pair, first = _grown(pair, capacity), _grown(first, capacity)
                level = _grown(level, capacity)
        else:  # a new run
            if runs + 1 == run_start.size:
                run_start = _grown(run_start, 2 * run_start.size)
            run_start[runs], runs = p, runs + 1
        kept = (np.zeros(0), posting, votes, feature, pair, first, level)
        at = (p, word_index.size, occurrence, _PAST, used, levels)
        p, occurrence, used, levels, full = _cast_run(
            postings, 0, keep, tables, rule, scratch, kept, at
        )
    run_start[runs] = word_index.size
    kept = (posting[:used], votes[:used], feature[:used], pair[:used], first[:used])
    if len(keep) != 2 or levels == 1:
        return (*kept, run_start[: runs + 1])
    # Level by level, as the numpy path keeps them: a stable counting sort.
    offset = np.zeros(levels + 1, np.int64)
    for i in range(used):
        offset[level[i] + 1] += 1
    for k in range(levels):
        offset[k + 1] += offset[k]
    order = np.empty(used, np.int64)
    for i in range(used):
        order[offset[level[i]]] = i
        offset[level[i]] += 1
    kept = (kept[0][order], kept[1][order], kept[2][order], kept[3][order], kept[4][order])
    return (*kept, run_start[: runs + 1])


@jit
def _cast_run(postings, size, keep, tables, rule, scratch, kept, at):
    """The pass over one run of postings of one word, `at = (first posting, end, its first
    occurrence, bound, votes kept, levels)`, until the run or `end` ends, a pk past `bound`
    (with the sums) or the arrays of the votes kept are full; returns `(next posting, its
    first occurrence, votes kept, levels, whether full)`. Each occurrence's distance to
    each query feature of its word; the votes within the threshold, damped on the database
    side (Jégou, Douze & Schmid, CVPR 2009, §4.1: `sqrt` divides each of an occurrence's
    `c` votes by √c, `best` keeps its nearest query feature, ties to the lowest level); a
    level's votes of one posting summed and divided by √n with burstiness (same paper).
    The loop calls nothing (a call costs more than a posting's work) and casts the common
    pair (one occurrence, one query feature) without a branch."""
    word_index, tfs, signatures, image_pks = postings
    count, start, features, slot_signatures, word_vote, vote_of_distance, share, tf_weight = tables
    threshold, burstiness, database = rule
    distance, factor, values, vote_or_zero = scratch
    sums, posting, votes, feature, pair, first, level = kept
    p, end, occurrence, bound, used, levels = at
    if p >= end:
        return p, occurrence, used, levels, False
    fail, capacity, w = threshold + 1, posting.size, word_index[p]
    m, slot, word_share, vote_of_word = count[w], start[w], share[w], word_vote[w]
    query_signature = slot_signatures[slot] if m else np.uint64(0)
    feature_of_word, levels = features[slot] if m else 0, max(levels, m)
    # Unsigned indices below: numba adds no wraparound of negative ones, which would cost
    # as much as the work in this loop.
    while p < end and word_index[np.uintp(p)] == w:
        at = np.uintp(p)
        tf, pk, weight = np.int64(tfs[at]), np.int64(image_pks[at]), 0.0
        if len(keep) == 0:
            if pk >= bound:
                break
            weight = word_share * tf_weight[np.uintp(tf)]
        elif used + m * tf > capacity:
            return p, occurrence, used, levels, True
        if m == 1 and tf == 1:  # most postings: one pair
            d = min(_popcount(signatures[np.uintp(occurrence)] ^ query_signature), fail)
            vote = vote_of_word * vote_or_zero[np.uintp(d)]
            if len(keep) == 0:
                weight += vote  # + 0.0 for a failing pair: `weight` unchanged
            else:  # written in any case, kept when it passes
                kept_at = np.uintp(used)
                posting[kept_at], votes[kept_at], feature[kept_at] = p, vote, feature_of_word
                if len(keep) == 2:
                    pair[kept_at], first[kept_at], level[kept_at] = occurrence, True, 0
                used += 1 if d < fail else 0
        elif m > 0:
            for j in range(tf):
                value, passing, nearest = signatures[occurrence + j], 0, fail
                for k in range(m):
                    d = _popcount(value ^ slot_signatures[slot + k])
                    passing += 1 if d <= threshold else 0
                    nearest = min(nearest, d)
                    distance[j * m + k] = d if d <= threshold else fail
                factor[j] = 1.0 / np.sqrt(passing) if passing > 1 and database == _SQRT else 1.0
                if passing > 1 and database == _BEST:
                    taken = False
                    for k in range(m):
                        keeps = distance[j * m + k] == nearest and not taken
                        taken |= keeps
                        distance[j * m + k] = distance[j * m + k] if keeps else fail
            for k in range(m):
                n = 0
                for j in range(tf):
                    d = distance[j * m + k]
                    if d <= threshold:
                        values[n] = vote_of_word * vote_of_distance[d] * factor[j]
                        n += 1
                if n == 0:
                    continue
                if len(keep) == 2:
                    root, i = (np.sqrt(n) if burstiness and n > 1 else 1.0), 0
                    for j in range(tf):
                        if distance[j * m + k] <= threshold:
                            votes[used] = values[i] / root if root != 1.0 else values[i]
                            posting[used], feature[used] = p, features[slot + k]
                            pair[used], first[used], level[used] = occurrence + j, i == 0, k
                            used, i = used + 1, i + 1
                    continue
                # A level's votes of one posting as `np.add.reduceat` sums them.
                total = values[0]
                if n == 2:
                    total += values[1]
                elif n > 2:
                    total += _pairwise(values, 1, n - 1)
                if burstiness and n > 1:
                    total /= np.sqrt(n)
                if len(keep) == 0:
                    weight += total
                else:
                    posting[used], votes[used], feature[used] = p, total, features[slot + k]
                    used += 1
        occurrence += tf
        if len(keep) == 0 and 0 <= pk < size:
            sums[np.uintp(pk)] += weight
        p += 1
    return p, occurrence, used, levels, False


@jit
def _grown(values, size):
    """`values` in an array of `size` (cut, or grown with garbage)."""
    out = np.empty(size, values.dtype)
    for i in range(min(size, values.size)):
        out[i] = values[i]
    return out


@jit
def _pairwise(values, first, size):
    """The sum of `values[first : first + size]` as `np.add.reduce` sums float64, so that
    a level's votes of one posting, `values[0] + Σ values[1:]` (`np.add.reduceat`), are
    the numpy path's to the bit: past 128, the two halves (at a multiple of 8) summed so
    (numpy recurses; this walks its tree on a stack: numba's cache holds no recursive
    function); below 8 in order; else eight partial sums by blocks of 8, then the rest."""
    starts, sizes = np.empty(64, np.int64), np.empty(64, np.int64)
    lefts, right = np.empty(64), np.zeros(64, np.bool_)  # right: summing the right half
    depth, starts[0], sizes[0] = 0, first, size
    while True:
        at, n = starts[depth], sizes[depth]
        if n > 128:  # descend into the left half
            right[depth], starts[depth + 1], sizes[depth + 1] = False, at, n // 2 - n // 2 % 8
            depth += 1
            continue
        total = -0.0
        if n < 8:
            for i in range(at, at + n):
                total += values[i]
        else:
            r, i = np.empty(8), 8
            for j in range(8):
                r[j] = values[at + j]
            while i < n - n % 8:
                for j in range(8):
                    r[j] += values[at + i + j]
                i += 8
            total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
            for rest in range(at + i, at + n):
                total += values[rest]
        depth -= 1
        while depth >= 0 and right[depth]:
            total = lefts[depth] + total
            depth -= 1
        if depth < 0:
            return total
        half = sizes[depth] // 2 - sizes[depth] // 2 % 8
        lefts[depth], right[depth] = total, True
        starts[depth + 1], sizes[depth + 1] = starts[depth] + half, sizes[depth] - half
        depth += 1


@jit
def _image_sums(word_index, tfs, image_pks, runs, size, weights, entries):
    """`CompiledPass.image_sums`, by tiles and runs as `_score`; `runs`: `(first posting
    (R + 1,), first vote (R,))`."""
    share, tf_weight = weights
    run_start, entry = runs[0], runs[1]
    cursor = _grown(run_start, run_start.size - 1)
    sums, tiles = np.zeros(size), -(-size // _TILE) + 1
    for tile in range(tiles):
        bound = (tile + 1) * _TILE if tile < tiles - 1 else _PAST
        for run in range(cursor.size):
            at = (cursor[run], run_start[run + 1], entry[run], bound)
            cursor[run], entry[run] = _sum_run(
                word_index, tfs, image_pks, share, tf_weight, entries, sums, at
            )
    return sums


@jit
def _sum_run(word_index, tfs, image_pks, share, tf_weight, entries, sums, at):
    """One run's postings from `at = (first posting, end, its first vote, bound)` up to a
    pk past `bound`; returns `(next posting, its first vote)`. The postings between two
    with votes are added in a loop of their own: most postings have none."""
    posting, vote, feature, scale = entries
    p, end, entry, bound = at
    if p >= end:
        return p, entry
    size, word_share = sums.size, share[word_index[p]]
    while p < end:  # unsigned indices: see `_cast_run`
        stop = end
        if entry < posting.size and posting[np.uintp(entry)] < end:
            stop = posting[np.uintp(entry)]
        while p < stop:
            pk = np.int64(image_pks[np.uintp(p)])
            if pk >= bound:
                return p, entry
            if 0 <= pk < size:
                sums[np.uintp(pk)] += word_share * tf_weight[np.uintp(tfs[np.uintp(p)])]
            p += 1
        if p == end:
            break
        pk = np.int64(image_pks[np.uintp(p)])
        if pk >= bound:
            return p, entry
        total = 0.0
        while entry < posting.size and posting[np.uintp(entry)] == p:  # its votes by level
            at = np.uintp(entry)
            total += vote[at] * scale[np.uintp(feature[at])]
            entry += 1
        if 0 <= pk < size:
            sums[np.uintp(pk)] += word_share * tf_weight[np.uintp(tfs[np.uintp(p)])] + total
        p += 1
    return p, entry


@jit
def _voted_in(posting, feature, first, image_pks, alive, num_features):
    counts = np.zeros(num_features, np.int64)
    use_first = first.size == posting.size and posting.size > 0
    for i in range(posting.size):  # unsigned indices: see `_cast_run`
        at = np.uintp(i)
        pk = np.int64(image_pks[np.uintp(posting[at])])
        if (not use_first or first[at]) and 0 <= pk < alive.size and alive[np.uintp(pk)]:
            counts[np.uintp(feature[at])] += 1
    return counts


@jit
def _live_votes(posting, vote, feature, occurrence, image_pks, alive, scaled, scale, q, db):
    """`CompiledPass.live_votes`: one pass over the pairs, the same product per vote."""
    n = 0
    for i in range(posting.size):  # unsigned indices: see `_cast_run`
        pk = np.int64(image_pks[np.uintp(posting[np.uintp(i)])])
        n += 1 if 0 <= pk < alive.size and alive[np.uintp(pk)] else 0
    pks, votes = np.empty(n, np.int64), np.empty(n)
    query_codes, db_codes = np.empty(n, q.dtype), np.empty(n, db.dtype)
    k = 0
    for i in range(posting.size):
        at = np.uintp(i)
        pk = np.int64(image_pks[np.uintp(posting[at])])
        if 0 <= pk < alive.size and alive[np.uintp(pk)]:
            f = np.uintp(feature[at])
            pks[k] = pk
            votes[k] = vote[at] * scale[f] if scaled else vote[at]
            query_codes[k], db_codes[k] = q[f], db[np.uintp(occurrence[at])]
            k += 1
    return pks, votes, query_codes, db_codes
