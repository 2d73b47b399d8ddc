"""Hierarchical k-means vocabulary tree (Nistér & Stewénius, CVPR 2006).

The tree is held as flat arrays so that quantisation descends all descriptors at once:

- `centers`  `(num_nodes, D) float32`: each node's cluster centre (the root's is unused);
- `children` `(num_nodes, k) int32`: child node ids, −1 where a node has fewer children;
- `words`    `(num_nodes,) int32`: the visual word of a leaf, −1 for an inner node.

Node 0 is the root. A node whose training set is too small to split becomes a leaf above
the maximum depth, so leaves may sit at different depths. The maximum depth is sized to the
training set (`VocabularyOptions.depth_for`) unless `sizing="max"`.

Training (`train_vocabulary`) runs one k-means per node, level by level, with the engine of
`VocabularyOptions.kmeans`:

- `"faiss"`: faiss k-means (scikit-learn's greedy k-means++ seeding, in numpy; Lloyd
  iterations in C++) on at most `branching × max_points_per_centre` sampled members of a
  node, then every member is assigned to its nearest centre. Much faster than scikit-learn on the ~10⁵ small nodes of
  a deep tree, whose cost is per-call overhead. Falls back to `"sklearn"` (with a warning)
  when faiss is not installed.
- `"sklearn"` (default): one scikit-learn `KMeans` per node on all its members, seeded in
  breadth-first order from the options' seed: the trees trained before the faiss engine,
  bit for bit. It stays the default until faiss trees match its retrieval quality: on the
  288 images of the shared benchmarks a faiss tree gave UKBench N-S 3.957 after
  verification against 3.979. Given a process pool (the bulk build's), it fits the many
  small nodes of a level in the pool's processes: the same tree, bit for bit.

Both are deterministic for a given seed; the two engines give different trees. A
scikit-learn node of more than 256 members sums its Lloyd chunks per OpenMP thread, so its
centres (not its labels) also depend, in the last bits, on the training process's OpenMP
thread count; faiss trees do not.
"""

from __future__ import annotations

import io
import json
import os
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack, nullcontext
from dataclasses import asdict, dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from viewfinder.indexer.descriptor_code import DescriptorCode
from viewfinder.indexer.hamming import HammingEmbedding, HammingOptions, train_hamming_embedding
from viewfinder.indexer.progress import progress_bar
from viewfinder.indexer.thread_limits import one_thread, one_thread_factory

#: Format version of the serialised tree; bump on incompatible changes.
VOCABULARY_FORMAT_VERSION = 1


#: Engines of `VocabularyOptions.kmeans`.
KMEANS_ENGINES = ("faiss", "sklearn")
#: `VocabularyOptions.sizing` values.
VOCABULARY_SIZINGS = ("auto", "max")
#: `sizing="auto"`: training descriptors per leaf of the largest tree it allows (see `depth_for`).
AUTO_DESCRIPTORS_PER_LEAF = 4


@dataclass(frozen=True)
class VocabularyOptions:
    """Training settings of the vocabulary tree."""

    branching: int = 10  # k: children per node
    depth: int = (
        6  # L: levels below the root; at most k**L leaves (with sizing "auto": the most levels)
    )
    # "auto": as few levels as `depth_for` needs for the training descriptors, never more
    # than `depth`; "max": always `depth` levels.
    sizing: str = "auto"
    max_training_descriptors: int = 1_000_000  # descriptors sampled for training
    kmeans_iterations: int = 20  # Lloyd iterations per node
    min_descriptors_to_split: int = (
        0  # a node with fewer descriptors stays a leaf; 0 → branching + 1
    )
    seed: int = 0  # seeds the sample and every k-means
    kmeans: str = "sklearn"  # k-means engine: "sklearn", or "faiss" (much faster, slightly weaker trees so far)
    max_points_per_centre: int = (
        256  # faiss: a node's k-means fits ≤ branching × this many members; 0 = all
    )

    def __post_init__(self) -> None:
        if self.kmeans not in KMEANS_ENGINES:
            raise ValueError(f"kmeans must be one of {KMEANS_ENGINES}, got {self.kmeans!r}")
        if self.sizing not in VOCABULARY_SIZINGS:
            raise ValueError(f"sizing must be one of {VOCABULARY_SIZINGS}, got {self.sizing!r}")

    def depth_for(self, num_descriptors: int) -> int:
        """Levels of a tree trained on `num_descriptors` descriptors: with `sizing="auto"`
        the smallest L ≤ `depth` such that k**L ≥ num_descriptors / AUTO_DESCRIPTORS_PER_LEAF;
        with "max", `depth`.

        A node of fewer than k + 1 descriptors is not split, so a tree free to grow ends
        with about one leaf per two training descriptors (61 822 leaves for the 127 416 of
        the 100 smvs-dvd covers), and a small collection pays for thousands of per-node
        k-means on nodes of a few dozen descriptors. Measured on 30 smvs-dvd covers
        (38 520 descriptors, k = 10) against their 120 phone photos: bag-of-words top-1
        0.367 / 0.783 / 0.925 / 0.933 / 0.933 at L = 2 / 3 / 4 / 5 / 6 (L = 5 and 6 give
        the same 13 276-leaf tree), top-1 after RANSAC 0.99–1.0 at every L; this rule picks
        L = 4. With k = 10 it keeps the full 6 levels from 400 000 descriptors up (the 288
        images of the shared benchmarks: about 427 000), so their tree is unchanged.
        """
        if self.sizing == "max":
            return self.depth
        wanted = num_descriptors / AUTO_DESCRIPTORS_PER_LEAF
        levels = 1
        while levels < self.depth and self.branching**levels < wanted:
            levels += 1
        return levels


@dataclass(frozen=True)
class VocabularyTree:
    """A trained vocabulary tree; see the module docstring for the array layout."""

    centers: np.ndarray
    children: np.ndarray
    words: np.ndarray
    options: VocabularyOptions
    # Projection to per-feature descriptor codes, trained on the same sample; optional.
    code: DescriptorCode | None = None
    # Per-word Hamming-embedding medians, trained on the same sample; optional.
    hamming: HammingEmbedding | None = None

    @property
    def num_words(self) -> int:
        return int(self.words.max()) + 1 if self.words.size else 0

    @property
    def branching(self) -> int:
        return int(self.children.shape[1])

    @cached_property
    def _parents_and_levels(self) -> tuple[np.ndarray, np.ndarray]:
        """`(num_nodes,) int64` parent of each node (−1 for the root) and its level."""
        parent = np.full(self.children.shape[0], -1, np.int64)
        rows, _ = np.nonzero(self.children >= 0)
        parent[self.children[self.children >= 0]] = rows
        level = np.zeros(self.children.shape[0], np.int64)
        frontier = np.array([0])
        while frontier.size:
            kids = self.children[frontier].ravel()
            kids = kids[kids >= 0]
            level[kids] = level[parent[kids]] + 1
            frontier = kids
        return parent, level

    def word_cells(self, level: int) -> np.ndarray:
        """`(num_words,) int32`: for each word, the node id of its ancestor at `level`
        (the word's own leaf when that leaf sits at or above `level`). Words sharing a cell
        fell into the same subtree; level 0 puts every word in one cell."""
        return self._level_cells(level)[0]

    def _level_cells(self, level: int) -> tuple[np.ndarray, np.ndarray]:
        """`word_cells(level)` and the sorted distinct cells, computed once per level."""
        if level < 0:
            raise ValueError(f"level must be >= 0, got {level}")
        if level not in self._cells_by_level:
            cells = self._word_cells(level)
            self._cells_by_level[level] = (cells, np.unique(cells))
        return self._cells_by_level[level]

    @cached_property
    def _cells_by_level(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        return {}

    def assign_cells(
        self, descriptors: np.ndarray, words: np.ndarray, level: int, count: int
    ) -> np.ndarray:
        """`(N, count) int32` cells for `(N, D)` descriptors quantised to `words`: column 0
        is the cell of the word (`word_cells`), the others the next cells at `level` by
        distance to their centres, nearest first (multiple assignment)."""
        cells, nodes = self._level_cells(level)
        own = cells[np.asarray(words)]
        if count <= 1 or own.size == 0:
            return own[:, None].astype(np.int32)
        centres = self.centers[nodes]
        x = np.asarray(descriptors, np.float32)
        d = np.einsum("nd,nd->n", centres, centres)[None, :] - 2.0 * (x @ centres.T)
        d[np.arange(own.size), np.searchsorted(nodes, own)] = -np.inf  # own cell first
        k = min(count, nodes.size)
        nearest = np.argpartition(d, k - 1, axis=1)[:, :k]
        order = np.argsort(np.take_along_axis(d, nearest, axis=1), axis=1)
        return nodes[np.take_along_axis(nearest, order, axis=1)].astype(np.int32)

    def nearby_words(
        self, descriptors: np.ndarray, words: np.ndarray, count: int, ratio: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Multiple assignment (Jégou, Douze & Schmid, ECCV 2008, §5): further words for
        `(N, D)` descriptors quantised to `(N,)` `words`, among the sibling leaves of each
        word, at most `count − 1` per descriptor, nearest first, each no farther from the
        descriptor than `ratio` times its own word's centre.

        Returns `(feature (M,) int64, word (M,) int32)`: descriptor `feature[i]` is also
        assigned to `word[i]`, grouped by descriptor. Greedy descent has already compared
        the descriptor with every sibling of its leaf, so these are the leaves it nearly fell
        into; leaves under another parent are not searched.
        """
        words = np.asarray(words, np.int64)
        empty = (np.zeros(0, np.int64), np.zeros(0, np.int32))
        if count <= 1 or not words.size:
            return empty
        parent, _ = self._parents_and_levels
        node = self._leaf_of_word[words]
        kids = self.children[np.maximum(parent[node], 0)]  # (N, k) siblings and the leaf itself
        valid = (kids >= 0) & (self.words[np.maximum(kids, 0)] >= 0) & (parent[node] >= 0)[:, None]
        safe = np.where(valid, kids, 0)
        x = np.asarray(descriptors, np.float32)
        d = self._center_sq_norms[safe] - 2.0 * np.einsum("nkd,nd->nk", self.centers[safe], x)
        d += np.einsum("nd,nd->n", x, x)[:, None]
        own = np.take_along_axis(d, np.argmax(kids == node[:, None], axis=1)[:, None], axis=1)
        near = valid & (kids != node[:, None]) & (d <= (ratio**2) * np.maximum(own, 0.0))
        d = np.where(near, d, np.inf)
        take = min(count - 1, kids.shape[1])
        order = np.argsort(d, axis=1, kind="stable")[:, :take]
        chosen = np.take_along_axis(near, order, 1)
        feature, column = np.nonzero(chosen)
        return feature.astype(np.int64), self.words[kids[feature, order[feature, column]]].astype(
            np.int32
        )

    @cached_property
    def _leaf_of_word(self) -> np.ndarray:
        """`(num_words,) int64`: the node of each word."""
        leaves = np.flatnonzero(self.words >= 0)
        out = np.zeros(self.num_words, np.int64)
        out[self.words[leaves]] = leaves
        return out

    def _word_cells(self, level: int) -> np.ndarray:
        parent, node_level = self._parents_and_levels
        cell = np.flatnonzero(self.words >= 0)
        cell = cell[np.argsort(self.words[cell])]
        deeper = node_level[cell] > level
        while deeper.any():
            cell[deeper] = parent[cell[deeper]]
            deeper = node_level[cell] > level
        return cell.astype(np.int32)

    def with_hamming(
        self, descriptors: np.ndarray, options: HammingOptions = HammingOptions()
    ) -> VocabularyTree:
        """This tree with a Hamming embedding learnt on `(N, D)` training descriptors: per
        word medians, falling back to the word's ancestors at levels `depth … 1` and then
        to the whole sample (see `viewfinder.indexer.hamming`)."""
        _, node_level = self._parents_and_levels
        ancestors = [
            self.word_cells(level) for level in range(1, int(node_level.max(initial=1)) + 1)
        ]
        hamming = train_hamming_embedding(
            descriptors, self.quantize(descriptors), ancestors, options
        )
        return replace(self, hamming=hamming)

    def signatures(self, descriptors: np.ndarray, words: np.ndarray) -> np.ndarray | None:
        """`(N,) uint64` Hamming signatures of descriptors quantised to `words`, or None
        when the tree has no Hamming embedding."""
        return None if self.hamming is None else self.hamming.signatures(descriptors, words)

    def quantize(self, descriptors: np.ndarray, chunk: int = 8192) -> np.ndarray:
        """Visual word of each descriptor by greedy descent of the tree.

        `(N, D) float32 → (N,) int32`. Costs k·L distance evaluations per descriptor,
        vectorised over all descriptors of a level at once (chunked to bound memory).
        """
        descriptors = np.ascontiguousarray(descriptors, dtype=np.float32)
        out = np.empty(descriptors.shape[0], np.int32)
        for start in range(0, descriptors.shape[0], chunk):
            out[start : start + chunk] = self._descend(descriptors[start : start + chunk])
        return out

    @cached_property
    def _center_sq_norms(self) -> np.ndarray:
        return np.einsum("nd,nd->n", self.centers, self.centers)

    def _descend(self, x: np.ndarray) -> np.ndarray:
        node = np.zeros(x.shape[0], np.int64)
        active = np.flatnonzero(self.words[node] < 0)
        sq = self._center_sq_norms
        while active.size:
            kids = self.children[node[active]]  # (A, k)
            valid = kids >= 0
            safe = np.where(valid, kids, 0)
            # ‖x − c‖² = ‖x‖² + ‖c‖² − 2 x·c; ‖x‖² is the same for every child.
            d = sq[safe] - 2.0 * np.einsum("akd,ad->ak", self.centers[safe], x[active])
            d[~valid] = np.inf
            node[active] = kids[np.arange(kids.shape[0]), np.argmin(d, axis=1)]
            active = active[self.words[node[active]] < 0]
        return self.words[node].astype(np.int32)

    # -- serialisation ---------------------------------------------------------------
    def to_bytes(self) -> bytes:
        """Serialise to `.npz` bytes (arrays plus the training options as JSON)."""
        buffer = io.BytesIO()
        np.savez_compressed(
            buffer,
            centers=self.centers,
            children=self.children,
            words=self.words,
            options=np.frombuffer(json.dumps(asdict(self.options)).encode(), np.uint8),
            version=np.array([VOCABULARY_FORMAT_VERSION]),
            **(
                {"code": np.frombuffer(self.code.to_bytes(), np.uint8)}
                if self.code is not None
                else {}
            ),
            **(
                {"hamming": np.frombuffer(self.hamming.to_bytes(), np.uint8)}
                if self.hamming is not None
                else {}
            ),
        )
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> VocabularyTree:
        with np.load(io.BytesIO(data)) as z:
            version = int(z["version"][0])
            if version != VOCABULARY_FORMAT_VERSION:
                raise ValueError(
                    f"vocabulary format {version} is not supported "
                    f"(expected {VOCABULARY_FORMAT_VERSION})"
                )
            options = _options_from_json(z["options"].tobytes().decode())
            code = DescriptorCode.from_bytes(z["code"].tobytes()) if "code" in z.files else None
            hamming = (
                HammingEmbedding.from_bytes(z["hamming"].tobytes())
                if "hamming" in z.files
                else None
            )
            return cls(z["centers"], z["children"], z["words"], options, code, hamming)

    def save(self, folder: Path) -> None:
        """Write the tree into `folder` (created) for `load`: every array as an uncompressed
        `.npy` file, the options as JSON. A working copy for processes on this machine (the
        bulk build's workers), written and read at disk speed; `to_bytes` is the stored
        artifact."""
        folder.mkdir(parents=True, exist_ok=True)
        for name, array in self._arrays().items():
            np.save(folder / f"{name}.npy", np.ascontiguousarray(array))
        meta = {"version": VOCABULARY_FORMAT_VERSION, "options": asdict(self.options)}
        (folder / "tree.json").write_text(json.dumps(meta))
        if self.code is not None:
            (folder / "code.bin").write_bytes(self.code.to_bytes())

    @classmethod
    def load(cls, folder: Path, mmap: bool = True) -> VocabularyTree:
        """The tree `save` wrote to `folder`. With `mmap` the arrays are read-only maps of
        the files: processes loading the same folder share one copy in the page cache."""
        meta = json.loads((folder / "tree.json").read_text())
        if meta["version"] != VOCABULARY_FORMAT_VERSION:
            raise ValueError(
                f"vocabulary format {meta['version']} is not supported "
                f"(expected {VOCABULARY_FORMAT_VERSION})"
            )
        arrays = {
            path.stem: np.asarray(np.load(path, mmap_mode="r" if mmap else None))
            for path in folder.glob("*.npy")
        }
        code_file = folder / "code.bin"
        code = DescriptorCode.from_bytes(code_file.read_bytes()) if code_file.exists() else None
        hamming = (
            HammingEmbedding(arrays["hamming_projection"], arrays["hamming_medians"])
            if "hamming_medians" in arrays
            else None
        )
        return cls(
            arrays["centers"],
            arrays["children"],
            arrays["words"],
            _options_from_json(json.dumps(meta["options"])),
            code,
            hamming,
        )

    def _arrays(self) -> dict[str, np.ndarray]:
        """Every array of the tree, by the file name `save` gives it."""
        arrays = {"centers": self.centers, "children": self.children, "words": self.words}
        if self.hamming is not None:
            arrays |= {
                "hamming_projection": self.hamming.projection,
                "hamming_medians": self.hamming.medians,
            }
        return arrays


def _options_from_json(text: str) -> VocabularyOptions:
    fields = json.loads(text)
    fields.setdefault("kmeans", "sklearn")  # a tree stored before the faiss engine
    fields.setdefault("sizing", "max")  # a tree stored before automatic sizing had its full depth
    return VocabularyOptions(**fields)


def sample_descriptors(
    descriptor_sets: list[np.ndarray], max_count: int, rng: np.random.Generator
) -> np.ndarray:
    """Concatenate descriptor sets and draw at most `max_count` rows without replacement."""
    all_desc = np.concatenate(
        [d for d in descriptor_sets if len(d)] or [np.zeros((0, 128), np.float32)]
    )
    if all_desc.shape[0] > max_count:
        all_desc = all_desc[np.sort(rng.choice(all_desc.shape[0], max_count, replace=False))]
    return np.ascontiguousarray(all_desc, dtype=np.float32)


#: faiss: a node with at least this many members × branching is clustered on all threads
#: (OpenMP inside faiss); smaller nodes, nearly all of a tree, on one thread, as their cost
#: is per-call overhead that OpenMP's start-up and barriers would only add to.
_OPENMP_MIN_DISTANCES = 1 << 20
#: Members assigned per faiss search on a node fitted on a sample (bounds the gathered copy).
_ASSIGN_CHUNK = 1 << 16
#: Seeding a node of at most this many points starts from the table of all their distances.
_SEEDING_TABLE_MAX = 48
#: Matrix products of at most this many multiply-adds, which OpenBLAS runs on one thread.
_MATMUL_MAX_WORK = 1 << 18

#: `map_tasks(fn, items)`: `fn(item)` of each item, in order, computed in other processes of
#: this machine (a process pool's `imap`); `fn` is a module-level function.
TaskMap = Callable[[Callable[[Any], Any], Sequence[Any]], Iterator[Any]]

#: `split_level(nodes, members)`: the `(labels, centres)` of each node's k-means, in order.
_SplitLevel = Callable[[list[int], list[np.ndarray]], Iterator[tuple[np.ndarray, np.ndarray]]]


def train_vocabulary(
    descriptors: np.ndarray,
    options: VocabularyOptions = VocabularyOptions(),
    progress: bool = False,
    map_tasks: TaskMap | None = None,
) -> VocabularyTree:
    """Train a vocabulary tree by recursive k-means on `(N, D) float32` descriptors.

    Each node's descriptors are split into `branching` clusters, breadth first, down to
    `options.depth_for(N)` levels (Nistér & Stewénius 2006, §3), by the engine of
    `options.kmeans` (see the module docstring). Deterministic for a given `options.seed`
    and engine (and, for scikit-learn, OpenMP thread count). The returned tree's options
    name the depth and the engine actually used (`"sklearn"` after a fallback).

    With `map_tasks` (a process pool of this machine, such as the bulk build's), the
    scikit-learn engine fits each level's small nodes in the pool's processes, which read
    the training descriptors from a temporary `.npy` file; the tree is the same, bit for bit.

    The progress bar counts descriptors: each descriptor advances it by 1/depth per level
    it is clustered at, and by all its remaining levels at once when its node stops
    splitting, so the bar ends at the number of training descriptors.
    """
    if options.branching < 2 or options.depth < 1:
        raise ValueError("branching must be ≥ 2 and depth ≥ 1")
    rng = np.random.default_rng(options.seed)
    x = descriptors
    if x.shape[0] > options.max_training_descriptors:
        x = x[np.sort(rng.choice(x.shape[0], options.max_training_descriptors, replace=False))]
    x = np.ascontiguousarray(x, dtype=np.float32)
    if not all(
        np.isfinite(x[i : i + _ASSIGN_CHUNK]).all() for i in range(0, x.shape[0], _ASSIGN_CHUNK)
    ):
        raise ValueError(
            "descriptors must be finite"
        )  # checked once here, not by every node's k-means
    options = replace(options, depth=options.depth_for(x.shape[0]))
    k, depth = options.branching, options.depth
    if x.shape[0] < k:
        raise ValueError(f"need at least {k} descriptors to train a vocabulary, got {x.shape[0]}")
    # A node of fewer than k descriptors cannot be split into k clusters.
    min_split = max(options.min_descriptors_to_split or k + 1, k)

    engine, faiss = options.kmeans, None
    if engine == "faiss":
        faiss = import_kmeans(
            "faiss"
        )  # imported here, like scikit-learn: both cost seconds to import
        if faiss is None:
            warnings.warn(
                "faiss is not installed: the vocabulary is trained with scikit-learn, "
                "which is much slower (pip install faiss-cpu)",
                RuntimeWarning,
                stacklevel=2,
            )
            engine = "sklearn"
    options = replace(options, kmeans=engine)

    bar = progress_bar(
        total=x.shape[0],
        desc=f"vocabulary {k}^{depth} ({engine})",
        unit="desc",
        enabled=progress,
        unit_scale=True,
    )
    with ExitStack() as stack:
        stack.callback(bar.close)
        if faiss is not None:
            split_level = stack.enter_context(_FaissKMeans(faiss, x, options)).split_level
        else:
            folder = None
            if map_tasks is not None:
                folder = Path(
                    stack.enter_context(
                        tempfile.TemporaryDirectory(prefix="viewfinder-vocabulary-")
                    )
                )
            split_level = _sklearn_kmeans(x, options, rng, map_tasks, folder)
            # k-means++'s distances are BLAS products of a few rows: BLAS threads cost more than
            # they save (several times the product on a busy machine), and give the same bits.
            stack.enter_context(one_thread("blas"))
        centers, children = _grow(x, k, depth, min_split, split_level, bar)
        if abs(bar.total - bar.n) <= 1e-6 * bar.total:  # the sum of the fractions, up to rounding
            bar.n = bar.total
    is_leaf = children[:, 0] < 0
    words = np.full(children.shape[0], -1, np.int32)
    words[is_leaf] = np.arange(int(is_leaf.sum()), dtype=np.int32)
    return VocabularyTree(centers, children, words, options)


def _grow(
    x: np.ndarray, k: int, depth: int, min_split: int, split_level: _SplitLevel, bar: Any
) -> tuple[np.ndarray, np.ndarray]:
    """Grow the tree breadth first, one level at a time: `(centers, children)` arrays.

    A level is held as one permutation of the descriptors, node after node, with the
    members per node; node ids are given in breadth-first order, so a level's nodes have
    consecutive ids and children have larger ids than their parent.
    """
    centres: list[np.ndarray] = [x.mean(axis=0, keepdims=True)]
    parents: list[int] = []
    rows: list[np.ndarray] = []
    perm = np.arange(x.shape[0])  # the level's descriptors, node after node
    sizes = np.array([x.shape[0]])  # descriptors per node of the level
    first = 0  # id of the level's first node
    next_id = 1
    for level in range(depth):
        splits = sizes >= min_split
        bar.update(
            int(sizes[~splits].sum()) * (depth - level) / depth
        )  # leaves above the maximum depth
        if not splits.any():
            break
        bounds = np.concatenate([[0], np.cumsum(sizes)]).tolist()
        nodes = np.flatnonzero(splits).tolist()
        members = [perm[bounds[i] : bounds[i + 1]] for i in nodes]
        child_perm = np.empty(int(sizes[splits].sum()), np.int64)
        child_sizes: list[np.ndarray] = []
        offset, level_first = 0, next_id
        results = split_level([first + i for i in nodes], members)
        for i, node_members, (labels, node_centres) in zip(nodes, members, results):
            counts = np.bincount(labels, minlength=k)
            child_perm[offset : offset + node_members.size] = node_members[
                np.argsort(labels, kind="stable")
            ]
            offset += node_members.size
            used = np.flatnonzero(counts)  # an empty cluster makes no child
            row = np.full(k, -1, np.int32)
            row[: used.size] = np.arange(next_id, next_id + used.size)
            next_id += used.size
            parents.append(first + i)
            rows.append(row)
            child_sizes.append(counts[used])
            centres.append(np.asarray(node_centres, np.float32)[used])
            bar.update(node_members.size / depth)
        perm, sizes, first = child_perm, np.concatenate(child_sizes), level_first
    children = np.full((next_id, k), -1, np.int32)
    if rows:
        children[parents] = np.stack(rows)
    return np.concatenate(centres).astype(np.float32, copy=False), children


def _sklearn_kmeans(
    x: np.ndarray,
    options: VocabularyOptions,
    rng: np.random.Generator,
    map_tasks: TaskMap | None,
    folder: Path | None,
) -> _SplitLevel:
    """scikit-learn k-means (k-means++ seeding) of each node on all its members, seeded from
    `rng` in breadth-first order: the trees of before faiss, bit for bit.

    A node of more than `_SKLEARN_CHUNK` members is fitted here on this process's OpenMP
    threads, as it always was: scikit-learn sums its Lloyd chunks per thread, so its centres
    depend on the thread count. The smaller ones, nearly every node of a deep tree, do not
    (one chunk, one thread), and with `map_tasks` they are fitted in the pool's processes
    (`_fit_nodes`), batched, reading the training descriptors from `folder`; without it,
    here. Either way they run with OpenMP held to one thread: scikit-learn's other parallel
    regions (the inertia) would wake the other threads several times per node, which costs
    more than the fit on a busy machine, and with `n_init=1` the inertia picks nothing.
    When this process's k-means runs on one thread anyway, every node goes to the pool.
    """
    kmeans = _SklearnFit()
    threaded = _sklearn_threads() > 1
    path = ""
    if map_tasks is not None and folder is not None:
        path = str(folder / "descriptors.npy")
        np.save(path, x)

    def split_level(
        nodes: list[int], members: list[np.ndarray]
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        # All the level's seeds first, one draw per node in breadth-first order, as ever.
        seeds = [int(rng.integers(2**31 - 1)) for _ in members]
        pooled = [
            i for i, m in enumerate(members) if path and (m.size <= _SKLEARN_CHUNK or not threaded)
        ]
        if not pooled or len(pooled) < _POOL_MIN_NODES:
            for node_members, seed in zip(members, seeds):
                yield kmeans.fit(x, node_members, seed, options)
            return
        is_pooled = np.zeros(len(members), bool)
        is_pooled[pooled] = True
        # The large nodes first, on all threads, while the pool waits; then the pool.
        here = {
            i: kmeans.fit(x, members[i], seeds[i], options)
            for i in np.flatnonzero(~is_pooled).tolist()
        }
        tasks = [
            _NodeTask(
                path,
                options.branching,
                options.kmeans_iterations,
                np.concatenate([members[i] for i in batch]),
                np.array([members[i].size for i in batch]),
                [seeds[i] for i in batch],
            )
            for batch in _batches([members[i].size for i in pooled], pooled)
        ]
        fitted = (result for results in map_tasks(_fit_nodes, tasks) for result in results)
        for i in range(len(members)):
            yield next(fitted) if is_pooled[i] else here.pop(i)

    return split_level


@dataclass(frozen=True)
class _NodeTask:
    """Nodes for `_fit_nodes`: the `.npy` file of the training descriptors, and each node's
    members (`(sum of sizes,) int64` rows of it, node after node) and k-means seed."""

    path: str
    branching: int
    iterations: int
    members: np.ndarray
    sizes: np.ndarray
    seeds: list[int]


def _fit_nodes(task: _NodeTask) -> list[tuple[np.ndarray, np.ndarray]]:
    """`(labels, centres)` of each node of `task`, fitted as `_SklearnFit.fit` does here (in a
    pool's process: the descriptors are mapped from the file, not sent)."""
    global _process_fit
    x = np.asarray(np.load(task.path, mmap_mode="r"))
    options = VocabularyOptions(branching=task.branching, kmeans_iterations=task.iterations)
    kmeans = _process_fit = _process_fit or _SklearnFit()
    bounds = np.concatenate([[0], np.cumsum(task.sizes)]).tolist()
    return [
        kmeans.fit(x, task.members[bounds[j] : bounds[j + 1]], seed, options, one_thread=True)
        for j, seed in enumerate(task.seeds)
    ]


#: A pool process's `_SklearnFit`, made on its first task.
_process_fit: _SklearnFit | None = None


def _batches(sizes: list[int], items: list[int]) -> Iterator[list[int]]:
    """`items` in consecutive batches of at most `_TASK_MEMBERS` members (the sum of their
    `sizes`) and `_TASK_NODES` items, at least one item each: a pool task costs a fraction
    of a millisecond, a node's fit several."""
    batch: list[int] = []
    total = 0
    for size, item in zip(sizes, items):
        if batch and (total + size > _TASK_MEMBERS or len(batch) >= _TASK_NODES):
            yield batch
            batch, total = [], 0
        batch.append(item)
        total += size
    if batch:
        yield batch


#: A level's small nodes go to the pool when there are at least this many: a pool's process
#: imports scikit-learn on its first task (about 2 s of CPU time each), which is worth it
#: only for a few seconds of fits (about 5 ms per node) or more.
_POOL_MIN_NODES = 2000
#: A pool task fits consecutive small nodes of at most this many members in all…
_TASK_MEMBERS = 4096
#: … and at most this many nodes.
_TASK_NODES = 64


class _SklearnFit:
    """One node's scikit-learn k-means, in this process.

    scikit-learn's input checks are skipped (`assume_finite`, `skip_parameter_validation`:
    the descriptors are checked once by `train_vocabulary`), and `KMeans` works in place on
    the gathered copy of the node's members (`copy_x=False`) instead of copying it again;
    neither changes a bit of the fit.
    """

    def __init__(self) -> None:
        self.KMeans = import_kmeans("sklearn")
        import sklearn

        self.config = lambda: sklearn.config_context(
            assume_finite=True, skip_parameter_validation=True
        )
        self.one_thread = one_thread_factory("openmp")

    def fit(
        self,
        x: np.ndarray,
        members: np.ndarray,
        seed: int,
        options: VocabularyOptions,
        one_thread: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """`(labels, centres)`: `(n,) int32` and `(branching, D) float32` of `x[members]`.
        One OpenMP thread for a node of at most `_SKLEARN_CHUNK` members (or with
        `one_thread`), else this process's threads."""
        km = self.KMeans(
            n_clusters=options.branching,
            n_init=1,
            max_iter=options.kmeans_iterations,
            random_state=seed,
            copy_x=False,
        )
        single = one_thread or members.size <= _SKLEARN_CHUNK
        with self.config(), self.one_thread() if single else nullcontext():
            labels = km.fit_predict(x[members])
        return labels, km.cluster_centers_


def import_kmeans(engine: str) -> Any:
    """Import the k-means engine `engine` ("sklearn" or "faiss"), which takes seconds, if it
    is not yet: the bulk build calls it while features are extracted. Returns scikit-learn's
    `KMeans` class or the faiss module (None when faiss is not installed).

    scikit-learn's OpenMP runtime is loaded with its idle threads set to sleep rather than
    spin (`OMP_WAIT_POLICY=PASSIVE` during the import, unless the policy is set already or
    the runtime loaded): a node's k-means enters dozens of short parallel regions, and on a
    busy machine a spinning thread takes the core from the one with work. Measured on 2
    cores at load 7: 20 ms instead of 220 ms per 374-member node on 2 threads; the fits are
    the same, bit for bit.
    """
    if engine == "faiss":
        try:
            import faiss
        except ImportError:
            return None
        return faiss
    if "OMP_WAIT_POLICY" in os.environ or "sklearn" in sys.modules:
        from sklearn.cluster import KMeans

        return KMeans
    with _import_lock:  # the environment is the process's: one import changes it at a time
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
        try:
            from sklearn.cluster import KMeans
        finally:
            os.environ.pop("OMP_WAIT_POLICY", None)
    return KMeans


_import_lock = threading.Lock()


def _sklearn_threads() -> int:
    """The OpenMP threads scikit-learn's k-means runs on in this process (its own rule: the
    OpenMP limit, at most the physical cores)."""
    try:
        from sklearn.utils._openmp_helpers import _openmp_effective_n_threads
    except ImportError:  # another scikit-learn: assume threads, which keeps large nodes here
        return 2
    return int(_openmp_effective_n_threads())


#: Samples per chunk of scikit-learn's Lloyd iterations (`sklearn.cluster._k_means_common.CHUNK_SIZE`),
#: which it spreads over at most one thread per chunk.
_SKLEARN_CHUNK = 256


class _FaissKMeans:
    """faiss k-means of the nodes: greedy k-means++ seeds (`_kmeans_plusplus`), then at most
    `kmeans_iterations` Lloyd steps (fewer once the objective stops changing) on at most
    `branching × max_points_per_centre` of a node's members, sampled with a seed drawn
    from the options' seed and the node id; then every member goes to its nearest centre.

    The seeding matters: with faiss's own (plain) k-means++ the trees train about twice as
    fast but quantise held-out descriptors slightly worse than scikit-learn's.

    Large nodes run on all the threads that threadpoolctl-style limits allow, small ones
    on one; faiss's OpenMP setting is restored on exit. A node's result does not depend on
    the number of threads.
    """

    def __init__(self, faiss, x: np.ndarray, options: VocabularyOptions):
        self.faiss, self.x, self.options = faiss, x, options
        cp = faiss.ClusteringParameters()
        cp.niter = options.kmeans_iterations
        cp.min_points_per_centroid = 1  # small nodes are normal in a tree: no warning
        cp.max_points_per_centroid = 1 << 30  # sampling is done here, reproducibly
        self.cp = cp  # seeds are given: faiss's own initialisation never runs
        per_centre = options.max_points_per_centre
        self.cap = options.branching * per_centre if per_centre > 0 else 0
        self.threads = _thread_budget()
        self.current_threads = -1

    def __enter__(self) -> _FaissKMeans:
        self.saved_threads = self.faiss.omp_get_max_threads()
        return self

    def __exit__(self, *exc) -> None:
        self.faiss.omp_set_num_threads(self.saved_threads)

    def _use_threads(self, threads: int) -> None:
        if threads != self.current_threads:
            self.faiss.omp_set_num_threads(threads)
            self.current_threads = threads

    def split_level(
        self, nodes: list[int], members: list[np.ndarray]
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        k = self.options.branching
        index = self.faiss.IndexFlatL2(self.x.shape[1])  # holds a node's centres while it is split
        # The seeding's uniform draws of all the level's nodes at once, from the options' seed
        # and the level's first node (a generator per node would cost more than its seeding).
        uniforms = np.random.default_rng(
            [_node_seed(self.options.seed, nodes[0]), nodes[0]]
        ).random((len(nodes), k, _seeding_trials(k)))
        for node, node_members, node_uniforms in zip(nodes, members, uniforms):
            large = node_members.size * k >= _OPENMP_MIN_DISTANCES
            self._use_threads(self.threads if large else 1)
            yield self._split(node, node_members, node_uniforms, index)

    def _split(
        self, node: int, members: np.ndarray, uniforms: np.ndarray, index
    ) -> tuple[np.ndarray, np.ndarray]:
        faiss, x, k = self.faiss, self.x, self.options.branching
        seed = _node_seed(self.options.seed, node)
        sampled = 0 < self.cap < members.size
        if sampled:
            rng = np.random.default_rng(seed)
            fit = members[np.sort(rng.choice(members.size, self.cap, replace=False))]
        else:
            fit = members
        xs = x if fit.size == x.shape[0] else x[fit]  # the root: no copy of everything
        clustering = faiss.Clustering(x.shape[1], k, self.cp)
        clustering.seed = seed
        faiss.copy_array_to_vector(_kmeans_plusplus(xs, uniforms).ravel(), clustering.centroids)
        index.reset()
        clustering.train(xs, index)  # leaves the final centres in the index
        if sampled:
            labels = np.empty(members.size, np.int64)
            for start in range(0, members.size, _ASSIGN_CHUNK):
                chunk = members[start : start + _ASSIGN_CHUNK]
                labels[start : start + chunk.size] = index.search(x[chunk], 1)[1][:, 0]
        else:
            labels = index.search(xs, 1)[1][:, 0]
        return labels, faiss.vector_float_to_array(clustering.centroids).reshape(k, x.shape[1])


def _seeding_trials(k: int) -> int:
    """Draws per seed of greedy k-means++: scikit-learn's 2 + ⌊ln k⌋."""
    return 2 + int(np.log(k))


def _kmeans_plusplus(x: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
    """`(k, D)` seeds of `(n ≥ k, D)` points by greedy k-means++, as scikit-learn's: D²
    sampling (Arthur & Vassilvitskii 2007) where each seed is the best, by the potential it
    leaves, of `trials` draws; `uniforms` `(k, trials)` in [0, 1) make the draws."""
    n = x.shape[0]
    sq = np.einsum("nd,nd->n", x, x)
    # Small nodes, most of them: all squared distances at once, then each step only looks up.
    table = (
        np.maximum(sq[:, None] + sq - 2.0 * _products(x, x), 0.0)
        if n <= _SEEDING_TABLE_MAX
        else None
    )

    def distances(rows: np.ndarray) -> np.ndarray:
        if table is not None:
            return table[rows]
        return np.maximum((sq[rows, None] + sq) - 2.0 * _products(x[rows], x), 0.0)

    picks = [min(int(uniforms[0, 0] * n), n - 1)]
    closest = distances(np.array(picks))[0]  # squared distance of each point to the seeds
    wide = np.float64 if n > 4096 else None  # float32 sums are exact enough for small nodes
    for draws in uniforms[1:]:
        cumulative = closest.cumsum(dtype=wide)
        if cumulative[-1] > 0:
            candidates = cumulative.searchsorted(draws * cumulative[-1], side="right")
        else:  # every point already is a seed
            candidates = (draws * n).astype(np.int64)
        np.minimum(candidates, n - 1, out=candidates)
        d = np.minimum(
            distances(candidates), closest
        )  # each candidate's new distances to the seeds
        best = int(d.sum(axis=1).argmin())
        closest = d[best]
        picks.append(int(candidates[best]))
    return x[picks]


def _products(rows: np.ndarray, x: np.ndarray) -> np.ndarray:
    """`(t, n)` dot products of `(t, D)` rows with `(n, D)` points on this thread alone:
    BLAS would spread the larger products over its threads, which costs several times more
    than it saves at these sizes, the more so on a busy machine."""
    if rows.shape[0] * x.shape[0] * x.shape[1] <= _MATMUL_MAX_WORK:
        return rows @ x.T
    return np.einsum("td,nd->tn", rows, x)


def _node_seed(seed: int, node: int) -> int:
    """A 31-bit seed for the k-means of `node`, mixed from the training seed (splitmix64)."""
    mask = (1 << 64) - 1
    z = (seed * 0x9E3779B97F4A7C15 + (node + 1) * 0xD1B54A32D192ED03) & mask
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
    return (z ^ (z >> 31)) & 0x7FFFFFFF


def _thread_budget() -> int:
    """Threads for faiss: the usable cores, capped by the current limits of the BLAS and
    OpenMP libraries already loaded (`threadpoolctl.threadpool_limits`, `OMP_NUM_THREADS`…)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    try:
        from threadpoolctl import threadpool_info

        limits = [int(info["num_threads"]) for info in threadpool_info() if info.get("num_threads")]
    except Exception:  # threadpoolctl (a scikit-learn dependency) missing or failing: no limit
        limits = []
    return max(1, min([cores, *limits]))
