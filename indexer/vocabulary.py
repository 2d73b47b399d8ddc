"""Hierarchical k-means vocabulary tree (Nistér & Stewénius, CVPR 2006): the trained tree,
quantisation and serialisation.

The tree is held as flat arrays so that quantisation descends all descriptors at once:

- `centers`  `(num_nodes, D) float32`: each node's cluster centre (the root's is unused);
- `children` `(num_nodes, k) int32`: child node ids, −1 where a node has fewer children;
- `words`    `(num_nodes,) int32`: the visual word of a leaf, −1 for an inner node.

Node 0 is the root. A node whose training set is too small to split becomes a leaf above
the maximum depth, so leaves may sit at different depths. The maximum depth is sized to the
training set (`VocabularyOptions.depth_for`) unless `sizing="max"`.

Training lives in `viewfinder.indexer.vocabulary_training` (with its k-means engines in
`viewfinder.indexer.vocabulary_kmeans`), which imports this module, never the reverse. The
options a tree was trained with, `VocabularyOptions`, are defined here because the tree
records them and stores them with its arrays.
"""

from __future__ import annotations

import io
import json
from dataclasses import asdict, dataclass, replace
from enum import Enum
from functools import cached_property
from pathlib import Path

import numpy as np

from viewfinder.indexer import tree_descent
from viewfinder.indexer.descriptor_code import DescriptorCode
from viewfinder.indexer.hamming import HammingEmbedding, HammingOptions, train_hamming_embedding

#: Format version of the serialised tree; bump on incompatible changes.
VOCABULARY_FORMAT_VERSION = 1

#: `VocabularyOptions.sizing` values.
VOCABULARY_SIZINGS = ("auto", "max")
#: `sizing="auto"`: training descriptors per leaf of the largest tree it allows (see `depth_for`).
AUTO_DESCRIPTORS_PER_LEAF = 4


class KMeansEngine(str, Enum):
    """The k-means engine that splits each node in training (`VocabularyOptions.kmeans`; the
    engines are in `viewfinder.indexer.vocabulary_kmeans`). The two give different trees.

    It is defined beside the options rather than the engines: the options check it, and a
    stored tree records the engine that trained it.
    """

    # One scikit-learn `KMeans` per node on all its members; the default.
    SKLEARN = "sklearn"
    # faiss k-means on a sample of each node's members; faster on a deep tree's many nodes.
    FAISS = "faiss"

    def __str__(self) -> str:
        """The value, as in the command line and the stored options."""
        return self.value


@dataclass(frozen=True)
class VocabularyOptions:
    """Training settings of the vocabulary tree, recorded in the tree trained with them.

    `kmeans` also accepts the engine's value as a plain string, which is checked (ValueError
    names a bad value), as `sizing` is.
    """

    branching: int = 10  # k: children per node
    # L: levels below the root, so at most k**L leaves; with sizing "auto", the most levels.
    depth: int = 6
    # "auto": as few levels as `depth_for` needs for the training descriptors, never more
    # than `depth`; "max": always `depth` levels.
    sizing: str = "auto"
    max_training_descriptors: int = 1_000_000  # descriptors sampled for training
    kmeans_iterations: int = 20  # Lloyd iterations per node
    # A node with fewer descriptors stays a leaf; 0: branching + 1.
    min_descriptors_to_split: int = 0
    seed: int = 0  # seeds the sample and every k-means
    kmeans: KMeansEngine = KMeansEngine.SKLEARN  # the engine that splits each node
    # faiss: a node's k-means fits at most branching × this many of its members; 0: all.
    max_points_per_centre: int = 256

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "kmeans", KMeansEngine(self.kmeans))
        except ValueError:
            engines = ", ".join(repr(engine.value) for engine in KMeansEngine)
            raise ValueError(f"kmeans must be one of {engines}, got {self.kmeans!r}") from None
        if self.sizing not in VOCABULARY_SIZINGS:
            raise ValueError(f"sizing must be one of {VOCABULARY_SIZINGS}, got {self.sizing!r}")

    def depth_for(self, num_descriptors: int) -> int:
        """Levels of a tree trained on `num_descriptors` descriptors: with `sizing="auto"`
        the smallest L ≤ `depth` such that k**L ≥ num_descriptors / AUTO_DESCRIPTORS_PER_LEAF;
        with "max", `depth`.

        A node of fewer than k + 1 descriptors is not split, so a tree free to grow ends
        with a leaf per few training descriptors, and a small collection pays for thousands
        of per-node k-means on nodes of a few dozen descriptors, for levels deeper than this
        rule picks that add little to retrieval. With k = 10 the rule keeps the full 6 levels
        above 400 000 training descriptors.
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
    """A trained vocabulary tree (`vocabulary_training.train_vocabulary` makes one); see the
    module docstring for the array layout. `options` are the settings it was trained with,
    naming the depth and the engine actually used."""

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
        x = np.ascontiguousarray(descriptors, np.float32)
        distances = (
            tree_descent.child_distances
            if tree_descent.enabled()
            else tree_descent.child_distances_numpy
        )
        d = distances(x, self._contiguous_centers, self._center_sq_norms, safe)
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

        `(N, D) float32 → (N,) int32`. Costs k·L distance evaluations per descriptor:
        compiled, one descriptor at a time (`tree_descent`, when `tree_descent.enabled()`),
        or vectorised over all descriptors of a level at once (chunked to bound memory).
        """
        descriptors = np.ascontiguousarray(descriptors, dtype=np.float32)
        if tree_descent.enabled():
            return tree_descent.descend(
                descriptors,
                self._contiguous_centers,
                self._center_sq_norms,
                self.children,
                self.words,
            )
        out = np.empty(descriptors.shape[0], np.int32)
        for start in range(0, descriptors.shape[0], chunk):
            out[start : start + chunk] = self._descend(descriptors[start : start + chunk])
        return out

    @cached_property
    def _contiguous_centers(self) -> np.ndarray:
        return np.ascontiguousarray(self.centers, np.float32)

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
    """The `VocabularyOptions` stored as the JSON object `text`."""
    fields = json.loads(text)
    # Options stored without these fields: the tree was trained by scikit-learn, and grown
    # to its full depth.
    fields.setdefault("kmeans", "sklearn")
    fields.setdefault("sizing", "max")
    return VocabularyOptions(**fields)
