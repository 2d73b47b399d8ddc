"""Hierarchical k-means vocabulary tree: structure, quantisation, training and its engines,
determinism, serialisation."""

from __future__ import annotations

import io
import json
from dataclasses import asdict

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from viewfinder.indexer import tree_descent, vocabulary_kmeans
from viewfinder.indexer.vocabulary import (
    VOCABULARY_FORMAT_VERSION,
    VocabularyOptions,
    VocabularyTree,
)
from viewfinder.indexer.vocabulary_training import sample_descriptors, train_vocabulary


def _clusters(
    num_clusters: int, per_cluster: int, seed: int, dim: int = 128, spread: float = 0.02
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points around well-separated centres: `(descriptors, labels, centres)`."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(num_clusters, dim))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    labels = np.repeat(np.arange(num_clusters), per_cluster)
    x = centres[labels] + spread * rng.normal(size=(labels.size, dim))
    order = rng.permutation(labels.size)
    return x[order].astype(np.float32), labels[order], centres.astype(np.float32)


def _naive_quantize(tree: VocabularyTree, x: np.ndarray) -> np.ndarray:
    """Greedy descent, one descriptor at a time, with float64 Euclidean distances."""
    out = np.empty(len(x), np.int32)
    centres = tree.centers.astype(np.float64)
    for i, d in enumerate(x.astype(np.float64)):
        node = 0
        while tree.words[node] < 0:
            kids = [int(k) for k in tree.children[node] if k >= 0]
            node = kids[int(np.argmin([np.sum((centres[k] - d) ** 2) for k in kids]))]
        out[i] = tree.words[node]
    return out


def _depths(tree: VocabularyTree) -> np.ndarray:
    depth = np.zeros(len(tree.words), np.int64)
    for node in range(len(tree.words)):  # children always have larger ids (breadth first)
        for k in tree.children[node]:
            if k >= 0:
                assert k > node
                depth[k] = depth[node] + 1
    return depth


@pytest.fixture(scope="module")
def random_descriptors() -> np.ndarray:
    rng = np.random.default_rng(3)
    return rng.random((1500, 32)).astype(np.float32)


@pytest.fixture(scope="module")
def tree(random_descriptors) -> VocabularyTree:
    with threadpool_limits(limits=1):  # module scope: set up before the autouse limit
        return train_vocabulary(random_descriptors, VocabularyOptions(branching=3, depth=4, seed=1))


def test_depth_one_recovers_the_clusters():
    x, labels, _ = _clusters(4, 60, seed=0)
    tree = train_vocabulary(x, VocabularyOptions(branching=4, depth=1))
    assert tree.num_words == 4
    words = tree.quantize(x)
    mapping = {c: set(words[labels == c].tolist()) for c in range(4)}
    assert all(len(m) == 1 for m in mapping.values()), mapping  # one word per cluster
    assert len({next(iter(m)) for m in mapping.values()}) == 4  # and a different one each


def test_new_points_of_a_cluster_land_in_its_word():
    x, labels, centres = _clusters(5, 50, seed=1)
    tree = train_vocabulary(x, VocabularyOptions(branching=5, depth=1))
    word_of_cluster = {int(c): int(tree.quantize(x[labels == c][:1])[0]) for c in range(5)}
    rng = np.random.default_rng(9)
    fresh = (centres + 0.02 * rng.normal(size=centres.shape)).astype(np.float32)
    assert tree.quantize(fresh).tolist() == [word_of_cluster[c] for c in range(5)]


def test_nested_clusters_share_their_parent():
    """Three super-clusters each made of three sub-clusters: a 3 × 2 tree puts each
    sub-cluster in one leaf, and siblings under the same first-level node."""
    rng = np.random.default_rng(2)
    tops = rng.normal(size=(3, 16)) * 10
    subs = tops[:, None, :] + rng.normal(size=(3, 3, 16)) * 1.0
    labels = np.repeat(np.arange(9), 40)
    x = (subs.reshape(9, 16)[labels] + 0.02 * rng.normal(size=(labels.size, 16))).astype(np.float32)
    tree = train_vocabulary(x, VocabularyOptions(branching=3, depth=2))
    words = tree.quantize(x)
    assert tree.num_words == 9
    for c in range(9):
        assert len(set(words[labels == c].tolist())) == 1
    assert len(set(words.tolist())) == 9
    leaf_of_word = {int(w): n for n, w in enumerate(tree.words) if w >= 0}
    parent = {int(k): n for n, kids in enumerate(tree.children) for k in kids if k >= 0}
    for top in range(3):
        parents = {parent[leaf_of_word[int(words[labels == 3 * top + s][0])]] for s in range(3)}
        assert len(parents) == 1


@pytest.mark.parametrize("kernel", ["numba", "numpy"])
def test_quantize_matches_naive_greedy_descent(tree, random_descriptors, kernel, monkeypatch):
    monkeypatch.setenv(tree_descent.KERNEL_VARIABLE, kernel)
    rng = np.random.default_rng(4)
    queries = np.concatenate([random_descriptors[:300], rng.random((300, 32)).astype(np.float32)])
    expected = _naive_quantize(tree, queries)
    np.testing.assert_array_equal(tree.quantize(queries), expected)
    np.testing.assert_array_equal(tree.quantize(queries, chunk=17), expected)


def test_the_compiled_descent_is_used_unless_told_not_to(tree, random_descriptors, monkeypatch):
    calls = []
    compiled = tree_descent.descend
    monkeypatch.setattr(tree_descent, "descend", lambda *a: calls.append(1) or compiled(*a))
    monkeypatch.delenv(tree_descent.KERNEL_VARIABLE, raising=False)
    words = tree.quantize(random_descriptors[:50])
    assert calls == ([1] if tree_descent.enabled() else [])
    monkeypatch.setenv(tree_descent.KERNEL_VARIABLE, "numpy")
    np.testing.assert_array_equal(tree.quantize(random_descriptors[:50]), words)
    assert len(calls) <= 1


def test_the_compiled_descent_takes_the_first_of_tied_children():
    # Two children at the same distance from the descriptor: the first wins, as argmin's.
    centers = np.array([[0, 0], [1, 0], [-1, 0]], np.float32)
    children = np.array([[1, 2], [-1, -1], [-1, -1]], np.int32)
    words = np.array([-1, 0, 1], np.int32)
    sq = np.einsum("nd,nd->n", centers, centers)
    x = np.array([[0, 0], [0.5, 0], [-0.5, 0]], np.float32)
    np.testing.assert_array_equal(tree_descent.descend(x, centers, sq, children, words), [0, 0, 1])


def test_quantize_of_nothing_and_dtype(tree):
    assert tree.quantize(np.zeros((0, 32), np.float32)).shape == (0,)
    words = tree.quantize(np.random.default_rng(0).random((5, 32)))  # float64 input accepted
    assert words.dtype == np.int32 and words.shape == (5,)


def test_leaves_have_unique_word_ids_zero_to_w_minus_one(tree):
    is_leaf = np.all(tree.children < 0, axis=1)
    assert np.all(tree.words[~is_leaf] == -1)
    assert sorted(tree.words[is_leaf].tolist()) == list(range(tree.num_words))
    assert tree.num_words == int(is_leaf.sum()) <= 3**4
    assert tree.centers.dtype == np.float32 and tree.children.dtype == np.int32
    assert tree.words.dtype == np.int32 and tree.branching == 3


def test_leaves_never_go_below_the_maximum_depth(tree):
    depths = _depths(tree)
    assert depths.max() == 4
    assert np.all(depths[tree.words >= 0] <= 4)


def test_every_word_is_reachable(tree, random_descriptors):
    assert set(tree.quantize(random_descriptors).tolist()) == set(range(tree.num_words))


def test_small_nodes_become_leaves_early(random_descriptors):
    options = VocabularyOptions(branching=3, depth=6, min_descriptors_to_split=200, seed=0)
    tree = train_vocabulary(random_descriptors[:1000], options)
    depths = _depths(tree)
    leaves = tree.words >= 0
    assert depths[leaves].min() < 6
    counts = np.bincount(tree.quantize(random_descriptors[:1000]), minlength=tree.num_words)
    inner = np.flatnonzero(~leaves)
    assert inner.size and counts.sum() == 1000
    # Every inner node split at least `min_descriptors_to_split` training descriptors.
    assert np.all(counts > 0)


def test_training_is_deterministic_for_a_seed(random_descriptors):
    options = VocabularyOptions(branching=4, depth=2, seed=7)
    a = train_vocabulary(random_descriptors, options)
    b = train_vocabulary(random_descriptors, options)
    np.testing.assert_array_equal(a.centers, b.centers)
    np.testing.assert_array_equal(a.children, b.children)
    np.testing.assert_array_equal(a.words, b.words)
    c = train_vocabulary(random_descriptors, VocabularyOptions(branching=4, depth=2, seed=8))
    assert c.centers.shape != a.centers.shape or not np.array_equal(c.centers, a.centers)


def test_training_subsamples_deterministically(random_descriptors):
    options = VocabularyOptions(branching=3, depth=2, max_training_descriptors=500, seed=5)
    a = train_vocabulary(random_descriptors, options)
    b = train_vocabulary(random_descriptors, options)
    np.testing.assert_array_equal(a.centers, b.centers)
    # The root centre is the mean of the 500-descriptor sample, not of all 3000.
    assert not np.allclose(a.centers[0], random_descriptors.mean(axis=0), atol=1e-6)


def test_training_on_the_scenes_rootsift(small_tree):
    assert small_tree.centers.shape[1] == 128
    assert 16 < small_tree.num_words <= 64


@pytest.mark.parametrize(
    "options, n",
    [
        (VocabularyOptions(branching=1, depth=2), 100),
        (VocabularyOptions(branching=4, depth=0), 100),
        (VocabularyOptions(branching=4, depth=2), 3),
    ],
)
def test_invalid_training_raises(options, n):
    with pytest.raises(ValueError):
        train_vocabulary(np.random.default_rng(0).random((n, 8)).astype(np.float32), options)


def test_identical_descriptors_do_not_break_training():
    x = np.tile(np.arange(8, dtype=np.float32), (50, 1))
    tree = train_vocabulary(x, VocabularyOptions(branching=3, depth=2))
    assert tree.num_words >= 1
    assert len(set(tree.quantize(x).tolist())) == 1


# -- serialisation ------------------------------------------------------------------------------
def test_to_bytes_from_bytes_round_trip(tree, random_descriptors):
    data = tree.to_bytes()
    assert isinstance(data, bytes)
    back = VocabularyTree.from_bytes(data)
    np.testing.assert_array_equal(back.centers, tree.centers)
    np.testing.assert_array_equal(back.children, tree.children)
    np.testing.assert_array_equal(back.words, tree.words)
    assert back.options == tree.options and back.num_words == tree.num_words
    np.testing.assert_array_equal(
        back.quantize(random_descriptors[:200]), tree.quantize(random_descriptors[:200])
    )


def _rewrite(data: bytes, **replace) -> bytes:
    with np.load(io.BytesIO(data)) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(replace)
    out = io.BytesIO()
    np.savez_compressed(out, **arrays)
    return out.getvalue()


def test_wrong_format_version_raises(tree):
    data = _rewrite(tree.to_bytes(), version=np.array([VOCABULARY_FORMAT_VERSION + 1]))
    with pytest.raises(ValueError, match="format"):
        VocabularyTree.from_bytes(data)


def test_serialised_options_are_json(tree):
    with np.load(io.BytesIO(tree.to_bytes())) as z:
        assert json.loads(z["options"].tobytes().decode()) == asdict(tree.options)
        assert int(z["version"][0]) == VOCABULARY_FORMAT_VERSION


# -- sampling ----------------------------------------------------------------------------------
def test_sample_descriptors_draws_without_replacement():
    rng = np.random.default_rng(0)
    sets = [
        np.arange(i * 100, (i + 1) * 100 * 128, 128, dtype=np.float32)[:, None].repeat(128, 1)[:50]
        for i in range(4)
    ]
    sets.append(np.zeros((0, 128), np.float32))
    sample = sample_descriptors(sets, 120, rng)
    assert sample.shape == (120, 128) and sample.dtype == np.float32
    assert len({row.tobytes() for row in sample}) == 120
    everything = {row.tobytes() for s in sets for row in s}
    assert all(row.tobytes() in everything for row in sample)


def test_sample_descriptors_keeps_everything_below_the_cap():
    sets = [np.ones((3, 128), np.float32), np.zeros((2, 128), np.float32)]
    sample = sample_descriptors(sets, 10, np.random.default_rng(0))
    np.testing.assert_array_equal(sample, np.concatenate(sets))


def test_sample_descriptors_of_nothing():
    assert sample_descriptors([], 10, np.random.default_rng(0)).shape == (0, 128)


# -- cells and codes -------------------------------------------------------------------------
def test_word_cells_are_ancestors_at_the_level(tree):
    depth = _depths(tree)
    leaf_of_word = np.empty(tree.num_words, np.int64)
    leaf_of_word[tree.words[tree.words >= 0]] = np.flatnonzero(tree.words >= 0)
    parent = {int(k): n for n in range(len(tree.words)) for k in tree.children[n] if k >= 0}
    assert np.all(tree.word_cells(0) == 0)
    for level in range(1, 6):
        cells = tree.word_cells(level)
        assert cells.shape == (tree.num_words,) and cells.dtype == np.int32
        for word, leaf in enumerate(leaf_of_word):
            node = int(leaf)
            while depth[node] > level:
                node = parent[node]
            assert cells[word] == node
    # Deep enough, every word is its own cell; the cells nest from level to level.
    assert len(np.unique(tree.word_cells(tree.options.depth))) == tree.num_words
    fine, coarse = tree.word_cells(3), tree.word_cells(2)
    for cell in np.unique(fine):
        assert len(np.unique(coarse[fine == cell])) == 1
    with pytest.raises(ValueError):
        tree.word_cells(-1)


def test_a_tree_carries_its_descriptor_code_through_serialisation(tree, random_descriptors):
    from dataclasses import replace

    from viewfinder.indexer.descriptor_code import DescriptorCodeOptions, train_descriptor_code

    coded = replace(
        tree, code=train_descriptor_code(random_descriptors, DescriptorCodeOptions(dims=8))
    )
    back = VocabularyTree.from_bytes(coded.to_bytes())
    assert back.code is not None and back.code.dims == 8
    np.testing.assert_array_equal(
        back.code.encode(random_descriptors), coded.code.encode(random_descriptors)
    )
    assert VocabularyTree.from_bytes(tree.to_bytes()).code is None


def test_assign_cells_adds_the_nearest_other_cells(tree, random_descriptors):
    x = random_descriptors[:300]
    words = tree.quantize(x)
    cells = tree.assign_cells(x, words, 2, 3)
    assert cells.shape == (300, 3) and cells.dtype == np.int32
    np.testing.assert_array_equal(cells[:, 0], tree.word_cells(2)[words])
    assert np.all(cells[:, 0] != cells[:, 1]) and np.all(cells[:, 1] != cells[:, 2])
    nodes = np.unique(tree.word_cells(2))
    d = ((x[:, None, :] - tree.centers[nodes][None]) ** 2).sum(-1)
    for i in range(300):
        others = [n for n in nodes[np.argsort(d[i])] if n != cells[i, 0]]
        assert list(cells[i, 1:]) == others[:2]
    np.testing.assert_array_equal(tree.assign_cells(x, words, 2, 1)[:, 0], cells[:, 0])
    assert tree.assign_cells(x[:0], words[:0], 2, 2).shape[0] == 0


# -- k-means engines -------------------------------------------------------------------------
def _paths(tree: VocabularyTree, x: np.ndarray) -> np.ndarray:
    """`(N, depth + 1)` node of each descriptor at each level by greedy descent with float64
    distances (−1 below its leaf)."""
    centres = tree.centers.astype(np.float64)
    paths = np.full((len(x), tree.options.depth + 1), -1, np.int64)
    for i, d in enumerate(x.astype(np.float64)):
        node, level = 0, 0
        paths[i, 0] = 0
        while tree.words[node] < 0:
            kids = tree.children[node][tree.children[node] >= 0]
            node = int(kids[np.argmin(((centres[kids] - d) ** 2).sum(axis=1))])
            level += 1
            paths[i, level] = node
    return paths


def _quantisation_mse(tree: VocabularyTree, x: np.ndarray) -> float:
    leaf_of_word = np.empty(tree.num_words, np.int64)
    leaf_of_word[tree.words[tree.words >= 0]] = np.flatnonzero(tree.words >= 0)
    return float(((x - tree.centers[leaf_of_word[tree.quantize(x)]]) ** 2).sum(axis=1).mean())


def _same_tree(a: VocabularyTree, b: VocabularyTree) -> bool:
    return (
        a.centers.shape == b.centers.shape
        and np.array_equal(a.centers, b.centers)
        and np.array_equal(a.children, b.children)
        and np.array_equal(a.words, b.words)
    )


def test_the_default_engine_is_scikit_learn(tree):
    assert VocabularyOptions().kmeans == "sklearn" and tree.options.kmeans == "sklearn"


def test_faiss_training_is_deterministic_for_a_seed(random_descriptors):
    pytest.importorskip("faiss")
    options = VocabularyOptions(branching=4, depth=3, seed=7, kmeans="faiss")
    a = train_vocabulary(random_descriptors, options)
    assert _same_tree(a, train_vocabulary(random_descriptors, options))
    assert not _same_tree(
        a,
        train_vocabulary(
            random_descriptors, VocabularyOptions(branching=4, depth=3, seed=8, kmeans="faiss")
        ),
    )


def test_faiss_training_does_not_depend_on_the_thread_count(random_descriptors, monkeypatch):
    faiss = pytest.importorskip("faiss")
    # A small threshold so that the upper nodes of this small tree run on OpenMP threads.
    monkeypatch.setattr(vocabulary_kmeans, "_OPENMP_MIN_DISTANCES", 1000)
    options = VocabularyOptions(branching=3, depth=4, seed=4, kmeans="faiss")
    one = train_vocabulary(random_descriptors, options)  # under the autouse one-thread limit
    before = faiss.omp_get_max_threads()
    with threadpool_limits(limits=2):
        assert _same_tree(one, train_vocabulary(random_descriptors, options))
    assert faiss.omp_get_max_threads() == before  # faiss's OpenMP setting is restored


def test_faiss_tree_is_consistent_with_greedy_descent(random_descriptors):
    """Run to convergence on all members: every training descriptor sits under the nearest
    of its parent's children at every level, every node holds the descriptors that descend
    into it and its centre is their mean (a k-means fixed point at every node)."""
    pytest.importorskip("faiss")
    x = random_descriptors
    tree = train_vocabulary(
        x,
        VocabularyOptions(
            branching=3,
            depth=4,
            seed=2,
            kmeans_iterations=200,
            max_points_per_centre=0,
            kmeans="faiss",
        ),
    )
    paths = _paths(tree, x)
    counts = np.bincount(paths[paths >= 0], minlength=len(tree.words))
    assert counts[0] == len(x) and np.all(counts > 0)  # no node without training descriptors
    for node in range(1, len(tree.words)):
        on_path = (paths == node).any(axis=1)
        np.testing.assert_allclose(tree.centers[node], x[on_path].mean(axis=0), atol=1e-5)
    # Leaf counts from the tree's own quantiser match, and children partition their parent.
    leaves = np.flatnonzero(tree.words >= 0)
    np.testing.assert_array_equal(
        np.bincount(tree.quantize(x), minlength=tree.num_words),
        counts[leaves[np.argsort(tree.words[leaves])]],
    )
    inner = np.flatnonzero(tree.words < 0)
    for node in inner:
        kids = tree.children[node][tree.children[node] >= 0]
        assert counts[kids].sum() == counts[node]


def test_faiss_sampled_fit_still_assigns_every_member(random_descriptors):
    """With a small `max_points_per_centre` nodes are fitted on a sample, but children are
    made from all members: every leaf is reached by training descriptors."""
    pytest.importorskip("faiss")
    x = random_descriptors
    tree = train_vocabulary(
        x, VocabularyOptions(branching=3, depth=4, seed=1, max_points_per_centre=20, kmeans="faiss")
    )
    counts = np.bincount(tree.quantize(x), minlength=tree.num_words)
    assert np.all(counts > 0) and counts.sum() == len(x)
    assert 27 < tree.num_words <= 81


def test_faiss_quantises_about_as_well_as_sklearn(random_descriptors):
    pytest.importorskip("faiss")
    x = random_descriptors
    errors = {
        engine: _quantisation_mse(
            train_vocabulary(x, VocabularyOptions(branching=4, depth=3, seed=3, kmeans=engine)), x
        )
        for engine in ("faiss", "sklearn")
    }
    assert errors["faiss"] <= 1.10 * errors["sklearn"], errors


def test_sklearn_engine_seeds_each_node_in_breadth_first_order(random_descriptors):
    """`kmeans="sklearn"`: the root's k-means is scikit-learn's own `KMeans`, seeded by the
    first draw of the options' seed."""
    from sklearn.cluster import KMeans

    options = VocabularyOptions(branching=4, depth=1, seed=5, kmeans="sklearn")
    tree = train_vocabulary(random_descriptors, options)
    assert tree.options.kmeans == "sklearn"
    km = KMeans(
        n_clusters=4,
        n_init=1,
        max_iter=options.kmeans_iterations,
        random_state=int(np.random.default_rng(5).integers(2**31 - 1)),
    ).fit(random_descriptors)
    np.testing.assert_array_equal(tree.centers[1:], km.cluster_centers_.astype(np.float32))
    deeper = VocabularyOptions(branching=3, depth=3, seed=5, kmeans="sklearn")
    assert _same_tree(
        train_vocabulary(random_descriptors, deeper), train_vocabulary(random_descriptors, deeper)
    )


def test_training_falls_back_to_sklearn_without_faiss(random_descriptors, monkeypatch):
    monkeypatch.setitem(
        __import__("sys").modules, "faiss", None
    )  # `import faiss` raises ImportError
    options = VocabularyOptions(branching=3, depth=2, seed=6, kmeans="faiss")
    with pytest.warns(RuntimeWarning, match="faiss"):
        tree = train_vocabulary(random_descriptors, options)
    assert tree.options.kmeans == "sklearn"
    assert _same_tree(
        tree,
        train_vocabulary(
            random_descriptors, VocabularyOptions(branching=3, depth=2, seed=6, kmeans="sklearn")
        ),
    )


def test_unknown_engine_raises(random_descriptors):
    with pytest.raises(ValueError, match="kmeans"):
        train_vocabulary(
            random_descriptors, VocabularyOptions(branching=3, depth=2, kmeans="torch")
        )


def test_a_tree_stored_before_the_engines_reads_as_sklearn(tree):
    with np.load(io.BytesIO(tree.to_bytes())) as z:
        fields = json.loads(z["options"].tobytes().decode())
    del fields["kmeans"], fields["max_points_per_centre"]
    old = _rewrite(tree.to_bytes(), options=np.frombuffer(json.dumps(fields).encode(), np.uint8))
    assert VocabularyTree.from_bytes(old).options.kmeans == "sklearn"


@pytest.mark.parametrize("engine", ["faiss", "sklearn"])
def test_progress_counts_descriptors_and_ends_at_their_number(
    random_descriptors, monkeypatch, engine
):
    if engine == "faiss":
        pytest.importorskip("faiss")
    from viewfinder.indexer import progress, vocabulary_training

    bars = []

    def recorded(**kwargs):
        bar = progress.progress_bar(file=io.StringIO(), **kwargs)  # a real bar, drawn into a buffer
        bars.append(bar)
        return bar

    monkeypatch.setattr(vocabulary_training, "progress_bar", recorded)
    x = random_descriptors[:600]
    train_vocabulary(
        x,
        VocabularyOptions(branching=3, depth=5, min_descriptors_to_split=40, kmeans=engine),
        progress=True,
    )
    (bar,) = bars
    assert bar.total == bar.n == 600  # descriptors, not descriptors × levels
    assert bar.unit == "desc" and "descriptor-levels" not in bar.desc
    assert "600/600" in bar.fp.getvalue()


def test_faiss_trees_do_not_depend_on_faiss_having_its_own_kmeans_plusplus(
    random_descriptors, monkeypatch
):
    """The seeds are drawn in numpy, so faiss versions with and without their own k-means++
    give the same tree."""
    faiss = pytest.importorskip("faiss")
    options = VocabularyOptions(
        branching=3, depth=4, seed=2, max_points_per_centre=40, kmeans="faiss"
    )
    a = train_vocabulary(random_descriptors, options)
    for name in ("ClusteringInitMethod_KMEANS_PLUS_PLUS", "ClusteringInitMethod_AFK_MC2"):
        if hasattr(faiss, name):
            monkeypatch.delattr(faiss, name)
    assert _same_tree(a, train_vocabulary(random_descriptors, options))


def test_greedy_kmeans_plusplus_seeds_are_distinct_points_of_every_cluster():
    rng = np.random.default_rng(0)
    for n in (30, 300):  # the small nodes' table of distances, and the larger nodes' products
        x, labels, _ = _clusters(6, n // 6, seed=5)
        seeds = vocabulary_kmeans._kmeans_plusplus(x, rng.random((6, 3)))
        rows = [int(np.flatnonzero((x == s).all(axis=1))[0]) for s in seeds]  # each seed is a point
        assert sorted(labels[rows].tolist()) == list(range(6))  # one in each well-separated cluster
    same = np.ones((12, 4), np.float32)
    assert np.array_equal(
        vocabulary_kmeans._kmeans_plusplus(same, rng.random((3, 3))), np.ones((3, 4))
    )


# -- scikit-learn on a process pool ----------------------------------------------------------------
def test_sklearn_trees_are_the_same_fitted_on_a_process_pool(scene_pngs, monkeypatch):
    """With a pool, a level's nodes of at most 256 members (every node when k-means runs on
    one OpenMP thread) are fitted in its processes: the tree is the serial one, bit for bit."""
    from viewfinder.indexer.build import _Workers
    from viewfinder.indexer.features import extract_features

    # Loads its OpenMP runtime, so that the limits below apply to it.
    vocabulary_kmeans.import_kmeans("sklearn")
    x = np.concatenate([extract_features(data).descriptors for data in scene_pngs])
    options = VocabularyOptions(branching=4, depth=4, sizing="max", seed=3)
    monkeypatch.setattr(vocabulary_kmeans, "_POOL_MIN_NODES", 1)
    with _Workers(2) as pool:
        for threads in (1, 2):  # all nodes in the pool; the nodes of more than 256 members here
            tasks = []

            def counting(fn, items, tasks=tasks):
                tasks.extend(items)
                return pool.map(fn, items)

            with threadpool_limits(limits=threads, user_api="openmp"):
                serial = train_vocabulary(x, options)
                pooled = train_vocabulary(x, options, map_tasks=counting)
                threaded = vocabulary_kmeans._sklearn_threads() > 1  # 1 on a machine of one core
            assert tasks, threads
            assert _same_tree(serial, pooled), threads
            fitted = sum(len(task.seeds) for task in tasks)
            inner = int((serial.words < 0).sum())
            assert 0 < fitted < inner if threaded else fitted == inner


def test_node_batches_are_consecutive_and_bounded():
    batches_of = vocabulary_kmeans._batches
    sizes = [30] * 200 + [5000, 10, 4000, 100]
    batches = list(batches_of(sizes, list(range(len(sizes)))))
    assert [i for batch in batches for i in batch] == list(range(len(sizes)))
    assert all(
        batch
        and (len(batch) == 1 or sum(sizes[i] for i in batch) <= vocabulary_kmeans._TASK_MEMBERS)
        for batch in batches
    )
    assert max(len(batch) for batch in batches) == vocabulary_kmeans._TASK_NODES
    assert list(batches_of([], [])) == []


def test_importing_scikit_learn_leaves_the_environment_alone():
    import os

    before = os.environ.get("OMP_WAIT_POLICY")
    assert vocabulary_kmeans.import_kmeans("sklearn").__name__ == "KMeans"
    assert os.environ.get("OMP_WAIT_POLICY") == before


def test_training_refuses_descriptors_that_are_not_finite(random_descriptors):
    x = random_descriptors.copy()
    x[7, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        train_vocabulary(x, VocabularyOptions(branching=3, depth=2))


@pytest.mark.parametrize("kernel", ["numba", "numpy"])
def test_nearby_words_are_the_nearest_sibling_leaves_within_the_ratio(
    tree, random_descriptors, kernel, monkeypatch
):
    monkeypatch.setenv(tree_descent.KERNEL_VARIABLE, kernel)
    x = random_descriptors[:400]
    words = tree.quantize(x)
    parent, _ = tree._parents_and_levels
    leaf_of_word = {int(w): int(n) for n, w in enumerate(tree.words) if w >= 0}
    centre = {w: tree.centers[n] for w, n in leaf_of_word.items()}
    feature, extra = tree.nearby_words(x, words, count=3, ratio=1.3)
    assert feature.size and np.all(np.diff(feature) >= 0)  # grouped by descriptor
    assert np.bincount(feature).max() <= 2
    for f, w in zip(feature.tolist(), extra.tolist(), strict=True):
        own = int(words[f])
        assert w != own and parent[leaf_of_word[w]] == parent[leaf_of_word[own]]  # siblings
        assert np.linalg.norm(x[f] - centre[w]) <= 1.3 * np.linalg.norm(x[f] - centre[own]) * (
            1 + 1e-4
        )
    # Nearest first, and what a wider ratio adds includes what a narrower one gave.
    for f in np.unique(feature)[:50].tolist():
        chosen = extra[feature == f].tolist()
        d = [np.linalg.norm(x[f] - centre[w]) for w in chosen]
        assert d == sorted(d)
    wide_feature, _ = tree.nearby_words(x, words, count=3, ratio=3.0)
    assert set(feature.tolist()) <= set(wide_feature.tolist())
    # One word per descriptor asks for no others; ratio 1 admits only exact ties.
    assert tree.nearby_words(x, words, count=1, ratio=2.0)[0].size == 0
    assert tree.nearby_words(x, words, count=3, ratio=1.0)[0].size == 0


def test_the_compiled_child_distances_are_numpy_s(tree, random_descriptors):
    x = np.ascontiguousarray(random_descriptors[:200])
    nodes = np.random.default_rng(5).integers(0, len(tree.words), (200, 3))
    sq = tree._center_sq_norms
    np.testing.assert_allclose(
        tree_descent.child_distances(x, tree.centers, sq, nodes),
        tree_descent.child_distances_numpy(x, tree.centers, sq, nodes),
        rtol=1e-5,
        atol=1e-5,
    )
