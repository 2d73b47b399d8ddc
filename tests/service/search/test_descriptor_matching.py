"""Descriptor-code matching: mutual nearest neighbours within cells, the ratio test,
one pass over several candidates."""

from __future__ import annotations

import numpy as np
import pytest

from viewfinder.service.search import hamming_kernel
from viewfinder.service.search.descriptor_matching import (
    DescriptorMatchingOptions,
    match_descriptors,
)


def _codes(rng: np.random.Generator, n: int, dims: int = 16) -> np.ndarray:
    return rng.integers(-100, 100, size=(n, dims)).astype(np.int8)


def _jitter(rng: np.random.Generator, codes: np.ndarray, amount: int = 2) -> np.ndarray:
    noise = rng.integers(-amount, amount + 1, size=codes.shape)
    return np.clip(codes.astype(np.int32) + noise, -127, 127).astype(np.int8)


def test_recovers_a_permutation_among_distractors():
    rng = np.random.default_rng(0)
    db = _codes(rng, 300)
    cells_db = rng.integers(0, 4, size=300)
    perm = rng.permutation(300)[:120]  # query features are noisy copies of 120 db features
    query = np.vstack([_jitter(rng, db[perm]), _codes(rng, 80)])
    cells_q = np.r_[cells_db[perm], rng.integers(0, 4, size=80)]
    (matches,) = match_descriptors(cells_q, query, [(cells_db, db)])
    assert matches.dtype == np.int32 and matches.shape[1] == 2
    truth = {(i, int(p)) for i, p in enumerate(perm)}
    found = {tuple(m) for m in matches.tolist()}
    assert len(found & truth) >= 115
    assert len(found - truth) <= 12  # most of the 80 distractors fail the ratio test
    # One-to-one and ordered by database index.
    assert len(set(matches[:, 0])) == len(matches) == len(set(matches[:, 1]))
    assert np.all(np.diff(matches[:, 1]) > 0)


def test_pairs_never_cross_cells():
    rng = np.random.default_rng(1)
    db = _codes(rng, 50)
    query = db.copy()
    cells_db = np.zeros(50, int)
    cells_q = np.ones(50, int)  # identical codes, but every query feature in another cell
    (matches,) = match_descriptors(cells_q, query, [(cells_db, db)])
    assert len(matches) == 0


def test_ratio_test_rejects_ambiguous_neighbours():
    rng = np.random.default_rng(2)
    db = _codes(rng, 40)
    # Two query features equally close to db feature 0: its nearest and second nearest tie.
    query = np.vstack([db[0], db[0], _codes(rng, 10)])
    cells = np.zeros(len(query), int)
    (matches,) = match_descriptors(cells, query, [(np.zeros(40, int), db)])
    assert 0 not in matches[:, 1]
    # A looser ratio cannot pass an exact tie either (strict inequality).
    (loose,) = match_descriptors(
        cells, query, [(np.zeros(40, int), db)], DescriptorMatchingOptions(ratio=1.0)
    )
    assert 0 not in loose[:, 1]


def test_each_candidate_is_matched_on_its_own():
    rng = np.random.default_rng(3)
    a, b = _codes(rng, 100), _codes(rng, 100)
    query = np.vstack([_jitter(rng, a[:60]), _jitter(rng, b[40:])])
    cells_q = np.zeros(len(query), int)
    out = match_descriptors(
        cells_q,
        query,
        [(np.zeros(100, int), a), (np.zeros(0, int), a[:0]), (np.zeros(100, int), b)],
    )
    assert len(out) == 3
    assert {tuple(m) for m in out[0].tolist()} >= {(i, i) for i in range(0, 60, 5)}
    assert len(out[1]) == 0
    truth_b = {(60 + i, 40 + i) for i in range(60)}
    assert len({tuple(m) for m in out[2].tolist()} & truth_b) >= 55
    # Matching each candidate separately gives the same pairs as one batched pass.
    alone = match_descriptors(cells_q, query, [(np.zeros(100, int), b)])[0]
    assert np.array_equal(alone, out[2])


def test_empty_inputs():
    rng = np.random.default_rng(4)
    db = _codes(rng, 10)
    assert [
        len(m) for m in match_descriptors(np.zeros(0, int), db[:0], [(np.zeros(10, int), db)])
    ] == [0]
    assert match_descriptors(np.zeros(10, int), db, []) == []
    single = match_descriptors(np.zeros(1, int), db[:1], [(np.zeros(10, int), db)])
    assert len(single[0]) == 0  # one query feature in the cell: no second neighbour


@pytest.mark.parametrize("kwargs", [{"cell_level": -1}, {"ratio": 0.0}, {"ratio": 1.2}])
def test_invalid_options_raise(kwargs):
    with pytest.raises(ValueError):
        DescriptorMatchingOptions(**kwargs)


@pytest.mark.parametrize("bits", [4, 8])
def test_stored_codes_decoded_once_give_the_pairs_of_decoded_codes(bits: int):
    from viewfinder.indexer.descriptor_code import DescriptorCodeOptions, train_descriptor_code

    rng = np.random.default_rng(6)
    descriptors = rng.random((2000, 128), np.float32)
    code = train_descriptor_code(descriptors, DescriptorCodeOptions(dims=16, bits=bits))
    db = [descriptors[i : i + n] for i, n in ((0, 300), (300, 0), (300, 500), (800, 200))]
    query = np.vstack([db[0][:120], db[2][100:250]]) + rng.normal(0, 0.01, (270, 128)).astype(
        np.float32
    )
    cells_q = rng.integers(0, 3, (len(query), 2))
    cells_db = [rng.integers(0, 3, len(d)) for d in db]
    query_codes = code.decode(code.encode(query))
    decoded = match_descriptors(
        cells_q,
        query_codes,
        [(c, code.decode(code.encode(d))) for c, d in zip(cells_db, db, strict=True)],
    )
    stored = match_descriptors(
        cells_q,
        query_codes,
        [(c, code.encode(d)) for c, d in zip(cells_db, db, strict=True)],
        decode=code.decode,
    )
    assert sum(len(m) for m in decoded) >= 50
    assert all(np.array_equal(a, b) for a, b in zip(decoded, stored, strict=True))


@pytest.mark.skipif(hamming_kernel.njit is None, reason="numba is not installed")
@pytest.mark.parametrize("integer", [True, False], ids=["tied-integer-codes", "float-codes"])
def test_the_compiled_cell_pass_gives_the_pairs_of_the_numpy_one(integer: bool, monkeypatch):
    rng = np.random.default_rng(7)
    db = []
    for size in rng.integers(0, 90, 40):  # 40 candidates, some empty
        codes = _codes(rng, int(size), 8) if integer else rng.normal(0, 1, (size, 8))
        db.append((rng.integers(0, 6, int(size)), codes.astype(np.float32)))
    source = np.vstack([codes for _, codes in db if len(codes)])
    query = np.vstack([source[rng.choice(len(source), 150)], _codes(rng, 60, 8)]).astype(np.float32)
    if not integer:
        query += rng.normal(0, 0.05, query.shape).astype(np.float32)
    cells_q = rng.integers(0, 6, (len(query), 2))
    runs = {}
    for kernel in ("numba", "numpy"):
        monkeypatch.setenv(hamming_kernel.KERNEL_VARIABLE, kernel)
        runs[kernel] = match_descriptors(cells_q, query, db, DescriptorMatchingOptions(ratio=0.9))
    assert sum(len(m) for m in runs["numpy"]) >= 100
    assert all(np.array_equal(a, b) for a, b in zip(runs["numba"], runs["numpy"], strict=True))
