"""`ResidentFeatures`: the keypoints and codes held in memory answer as the database does,
on every backend, for images loaded, added since, replaced and deleted; they stay within
their byte budget and cannot be written through."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from synthetic_entries import random_entries

from viewfinder.storage.index_store import IndexStore
from viewfinder.storage.resident_features import ResidentFeatures

NUM_WORDS = 50


def _coded(entries, seed: int, every: int = 1):
    """`entries` with random 16-byte codes, on every `every`-th one only."""
    rng = np.random.default_rng(seed)
    return [
        replace(e, codes=rng.integers(-128, 128, (e.words.size, 16), dtype=np.int8))
        if i % every == 0
        else e
        for i, e in enumerate(entries)
    ]


def _add(store: IndexStore, entries) -> list[int]:
    return store.add_images(entries, [(1.0, 1.0)] * len(entries))


def _same(held: dict, read: dict) -> None:
    assert held.keys() == read.keys()
    for pk, value in read.items():
        for a, b in zip(
            held[pk] if isinstance(value, tuple) else (held[pk],),
            value if isinstance(value, tuple) else (value,),
            strict=True,
        ):
            np.testing.assert_array_equal(a, b)


def test_the_copy_answers_as_the_database_through_adds_and_deletes(store):
    first = _add(store, _coded(random_entries(12, NUM_WORDS, seed=1), seed=2, every=2))
    with store.read() as reader:
        resident = ResidentFeatures.load(reader, batch_size=5)
    assert len(resident) == 12 and resident.nbytes > 0
    store.delete_image("img3")
    later = _add(store, _coded(random_entries(4, NUM_WORDS, seed=3, prefix="new"), seed=4))
    replaced = _add(store, _coded(random_entries(1, NUM_WORDS, seed=5), seed=6))  # img0 again
    asked = [*first, *later, *replaced, 10**6]
    with store.read() as reader:
        for _ in range(2):  # the images read through the first time are held the second
            _same(resident.keypoints(asked, reader.read_keypoints), reader.read_keypoints(asked))
            _same(
                resident.descriptor_codes(asked, reader.read_descriptor_codes),
                reader.read_descriptor_codes(asked),
            )
        reader.resident = resident
        _same(reader.keypoints(asked), reader.read_keypoints(asked))
    assert len(resident) == 12 + 4 + 1  # the pk never stored is not held
    assert not (resident.keypoints(first, dict)[first[0]][0].flags.writeable)


def test_images_without_codes_are_known_to_have_none(store):
    pks = _add(store, random_entries(3, NUM_WORDS, seed=7))
    with store.read() as reader:
        resident = ResidentFeatures.load(reader)
    calls = []

    def read(asked):
        calls.append(list(asked))
        return {}

    assert resident.descriptor_codes(pks, read) == {} and calls == []


def test_the_budget_bounds_what_is_held(store):
    pks = _add(store, _coded(random_entries(10, NUM_WORDS, seed=8, min_features=20), seed=9))
    with store.read() as reader:
        whole = ResidentFeatures.load(reader)
        budget = whole.nbytes // 3
        bounded = ResidentFeatures.load(reader, budget=budget, batch_size=2)
        assert 0 < bounded.nbytes <= budget and len(bounded) < len(pks)
        _same(bounded.keypoints(pks, reader.read_keypoints), reader.read_keypoints(pks))
        assert bounded.nbytes <= budget


@pytest.mark.parametrize("budget", [0, 1])
def test_an_empty_copy_reads_everything_through(store, budget):
    pks = _add(store, _coded(random_entries(4, NUM_WORDS, seed=10), seed=11))
    resident = ResidentFeatures(budget)
    with store.read() as reader:
        _same(resident.keypoints(pks, reader.read_keypoints), reader.read_keypoints(pks))
    assert len(resident) == (len(pks) if budget == 0 else 0)
