"""Hierarchical k-means vocabulary tree (Nistér & Stewénius, CVPR 2006).

The tree is held as flat arrays so that quantisation descends all descriptors at once:

- `centers`  `(num_nodes, D) float32`: each node's cluster centre (the root's is unused);
- `children` `(num_nodes, k) int32`: child node ids, −1 where a node has fewer children;
- `words`    `(num_nodes,) int32`: the visual word of a leaf, −1 for an inner node.

Node 0 is the root. A node whose training set is too small to split becomes a leaf above
the maximum depth, so leaves may sit at different depths.
"""

from __future__ import annotations

import io
from collections import deque
import json
from dataclasses import asdict, dataclass
from functools import cached_property

import numpy as np
from tqdm import tqdm

from viewfinder.indexer.descriptor_code import DescriptorCode

#: Format version of the serialised tree; bump on incompatible changes.
VOCABULARY_FORMAT_VERSION = 1


@dataclass(frozen=True)
class VocabularyOptions:
    """Training settings of the vocabulary tree."""

    branching: int = 10  # k: children per node
    depth: int = 6  # L: levels below the root; at most k**L leaves
    max_training_descriptors: int = 1_000_000  # descriptors sampled for training
    kmeans_iterations: int = 20  # Lloyd iterations per node
    min_descriptors_to_split: int = 0  # a node with fewer descriptors stays a leaf; 0 → branching + 1
    seed: int = 0  # seeds the sample and every k-means


@dataclass(frozen=True)
class VocabularyTree:
    """A trained vocabulary tree; see the module docstring for the array layout."""

    centers: np.ndarray
    children: np.ndarray
    words: np.ndarray
    options: VocabularyOptions
    # Projection to per-feature descriptor codes, trained on the same sample; optional.
    code: DescriptorCode | None = None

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

    def assign_cells(self, descriptors: np.ndarray, words: np.ndarray, level: int, count: int) -> np.ndarray:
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

    def _word_cells(self, level: int) -> np.ndarray:
        parent, node_level = self._parents_and_levels
        cell = np.flatnonzero(self.words >= 0)
        cell = cell[np.argsort(self.words[cell])]
        deeper = node_level[cell] > level
        while deeper.any():
            cell[deeper] = parent[cell[deeper]]
            deeper = node_level[cell] > level
        return cell.astype(np.int32)

    def quantize(self, descriptors: np.ndarray, chunk: int = 8192) -> np.ndarray:
        """Visual word of each descriptor by greedy descent of the tree.

        `(N, D) float32 → (N,) int32`. Costs k·L distance evaluations per descriptor,
        vectorised over all descriptors of a level at once (chunked to bound memory).
        """
        descriptors = np.ascontiguousarray(descriptors, dtype=np.float32)
        out = np.empty(descriptors.shape[0], np.int32)
        for start in range(0, descriptors.shape[0], chunk):
            out[start:start + chunk] = self._descend(descriptors[start:start + chunk])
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
            buffer, centers=self.centers, children=self.children, words=self.words,
            options=np.frombuffer(json.dumps(asdict(self.options)).encode(), np.uint8),
            version=np.array([VOCABULARY_FORMAT_VERSION]),
            **({"code": np.frombuffer(self.code.to_bytes(), np.uint8)} if self.code is not None else {}),
        )
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> "VocabularyTree":
        with np.load(io.BytesIO(data)) as z:
            version = int(z["version"][0])
            if version != VOCABULARY_FORMAT_VERSION:
                raise ValueError(f"vocabulary format {version} is not supported "
                                 f"(expected {VOCABULARY_FORMAT_VERSION})")
            options = VocabularyOptions(**json.loads(z["options"].tobytes().decode()))
            code = DescriptorCode.from_bytes(z["code"].tobytes()) if "code" in z.files else None
            return cls(z["centers"], z["children"], z["words"], options, code)


def sample_descriptors(descriptor_sets: list[np.ndarray], max_count: int,
                       rng: np.random.Generator) -> np.ndarray:
    """Concatenate descriptor sets and draw at most `max_count` rows without replacement."""
    all_desc = np.concatenate([d for d in descriptor_sets if len(d)] or [np.zeros((0, 128), np.float32)])
    if all_desc.shape[0] > max_count:
        all_desc = all_desc[np.sort(rng.choice(all_desc.shape[0], max_count, replace=False))]
    return np.ascontiguousarray(all_desc, dtype=np.float32)


def train_vocabulary(descriptors: np.ndarray, options: VocabularyOptions = VocabularyOptions(),
                     progress: bool = False) -> VocabularyTree:
    """Train a vocabulary tree by recursive k-means on `(N, D) float32` descriptors.

    Each node's descriptors are split by scikit-learn k-means (k-means++ seeding) into
    `branching` clusters, breadth first, down to `depth` levels (Nistér & Stewénius 2006,
    §3). Deterministic for a given `options.seed`.
    """
    from sklearn.cluster import KMeans  # imported here: scikit-learn costs seconds to import

    k, depth = options.branching, options.depth
    if k < 2 or depth < 1:
        raise ValueError("branching must be ≥ 2 and depth ≥ 1")
    rng = np.random.default_rng(options.seed)
    x = descriptors
    if x.shape[0] > options.max_training_descriptors:
        x = x[np.sort(rng.choice(x.shape[0], options.max_training_descriptors, replace=False))]
    x = np.ascontiguousarray(x, dtype=np.float32)
    if x.shape[0] < k:
        raise ValueError(f"need at least {k} descriptors to train a vocabulary, got {x.shape[0]}")
    min_split = options.min_descriptors_to_split or k + 1

    centers: list[np.ndarray] = [x.mean(axis=0)]
    children: list[list[int]] = [[]]
    level_of = [0]
    queue: deque[tuple[int, np.ndarray]] = deque([(0, np.arange(x.shape[0]))])
    bar = tqdm(total=x.shape[0] * depth, desc="vocabulary", unit="desc", disable=not progress,
               unit_scale=True)
    while queue:
        node, members = queue.popleft()
        level = level_of[node]
        if level >= depth or members.size < min_split:
            bar.update(members.size * (depth - level))
            continue
        km = KMeans(n_clusters=k, n_init=1, max_iter=options.kmeans_iterations,
                    random_state=int(rng.integers(2**31 - 1)))
        labels = km.fit_predict(x[members])
        bar.update(members.size)
        for c in range(k):
            child_members = members[labels == c]
            if child_members.size == 0:
                continue
            child = len(centers)
            centers.append(km.cluster_centers_[c])
            children.append([])
            level_of.append(level + 1)
            children[node].append(child)
            queue.append((child, child_members))
    bar.close()

    num_nodes = len(centers)
    child_table = np.full((num_nodes, k), -1, np.int32)
    for node, kids in enumerate(children):
        child_table[node, : len(kids)] = kids
    is_leaf = child_table[:, 0] < 0
    words = np.full(num_nodes, -1, np.int32)
    words[is_leaf] = np.arange(int(is_leaf.sum()), dtype=np.int32)
    return VocabularyTree(np.asarray(centers, np.float32), child_table, words, options)
