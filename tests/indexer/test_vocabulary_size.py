"""The vocabulary's automatic depth, its command-line flags, and the tree's working copy."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from viewfinder.indexer.vocabulary import (
    AUTO_DESCRIPTORS_PER_LEAF,
    KMeansEngine,
    VocabularyOptions,
    VocabularyTree,
)
from viewfinder.indexer.vocabulary_training import train_vocabulary
from viewfinder.service.cli import app
from viewfinder.service.cli.index import VocabularySize, build_options


@pytest.mark.parametrize(
    ("num_descriptors", "depth"),
    [
        (427_000, 6),  # the 288 images of the shared benchmarks: the tree of before
        (400_001, 6),
        (400_000, 5),
        (127_416, 5),  # the 100 smvs-dvd covers
        (38_520, 4),  # 30 of them
        (12_000, 4),
        (4_000, 3),
        (40, 1),
        (0, 1),
    ],
)
def test_auto_depth_is_the_smallest_whose_leaves_cover_a_quarter_of_the_descriptors(
    num_descriptors, depth
):
    options = VocabularyOptions()
    assert options.sizing == "auto" and options.branching == 10 and options.depth == 6
    assert options.depth_for(num_descriptors) == depth
    assert 10**depth >= num_descriptors / AUTO_DESCRIPTORS_PER_LEAF or depth == options.depth
    assert depth == 1 or 10 ** (depth - 1) < num_descriptors / AUTO_DESCRIPTORS_PER_LEAF


def test_auto_never_grows_past_the_depth_and_max_keeps_it():
    assert VocabularyOptions(depth=3).depth_for(10**9) == 3
    assert VocabularyOptions(branching=4, depth=5).depth_for(1000) == 4  # 4**4 = 256 ≥ 250
    assert VocabularyOptions(sizing="max").depth_for(40) == 6


@pytest.mark.parametrize("fields", [{"sizing": "huge"}, {"kmeans": "torch"}])
def test_unknown_sizing_or_engine_is_refused(fields):
    with pytest.raises(ValueError, match=next(iter(fields))):
        VocabularyOptions(**fields)


def test_the_engine_is_an_enum_that_also_takes_its_value():
    assert VocabularyOptions(kmeans="faiss").kmeans is KMeansEngine.FAISS
    assert VocabularyOptions(kmeans="faiss") == VocabularyOptions(kmeans=KMeansEngine.FAISS)
    assert f"{VocabularyOptions().kmeans}" == "sklearn"
    with pytest.raises(ValueError, match="'torch'"):
        VocabularyOptions(kmeans="torch")


def test_training_records_the_depth_it_used():
    x = (
        np.random.default_rng(0).random((400, 16)).astype(np.float32)
    )  # auto: 4**4 = 256 ≥ 400 / 4 > 4**3
    auto = train_vocabulary(x, VocabularyOptions(branching=4, depth=6, seed=1))
    full = train_vocabulary(x, VocabularyOptions(branching=4, depth=6, seed=1, sizing="max"))
    assert auto.options.depth == 4 and auto.options.sizing == "auto"
    assert full.options.depth == 6 and auto.num_words <= full.num_words
    assert VocabularyTree.from_bytes(auto.to_bytes()).options == auto.options


def test_save_and_load_give_the_same_tree(tmp_path):
    from dataclasses import replace

    from viewfinder.indexer.descriptor_code import DescriptorCodeOptions, train_descriptor_code

    x = np.random.default_rng(1).random((600, 128)).astype(np.float32)
    tree = train_vocabulary(x, VocabularyOptions(branching=3, depth=3, seed=2))
    tree = replace(tree, code=train_descriptor_code(x, DescriptorCodeOptions())).with_hamming(x)
    tree.save(tmp_path / "tree")
    for mmap in (True, False):
        copy = VocabularyTree.load(tmp_path / "tree", mmap=mmap)
        assert copy.options == tree.options
        words = tree.quantize(x)
        assert np.array_equal(copy.quantize(x), words)
        assert np.array_equal(copy.code.encode(x), tree.code.encode(x))
        assert np.array_equal(copy.signatures(x, words), tree.signatures(x, words))


def test_flags_map_onto_the_vocabulary_options():
    default = build_options(10, 6, 3000, 1024, 0, 200, 0, 32)
    assert default.vocabulary == VocabularyOptions()
    chosen = build_options(8, 4, 3000, 1024, 0, 200, 3, 32, VocabularySize.MAX, KMeansEngine.FAISS)
    assert chosen.vocabulary == VocabularyOptions(
        branching=8, depth=4, seed=3, sizing="max", kmeans="faiss"
    )


@pytest.mark.parametrize("command", ["build", "train"])
def test_build_and_train_show_and_check_the_choices(command, tmp_path):
    runner = CliRunner()
    shown = runner.invoke(app, [command, "--help"], terminal_width=200)
    assert shown.exit_code == 0, shown.output
    assert "auto|max" in shown.output and "sklearn|faiss" in shown.output
    refused = runner.invoke(
        app, [command, str(tmp_path), "--index", str(tmp_path / "i.sqlite"), "--kmeans", "torch"]
    )
    assert refused.exit_code == 2 and "torch" in refused.output
    refused = runner.invoke(
        app,
        [
            command,
            str(tmp_path),
            "--index",
            str(tmp_path / "i.sqlite"),
            "--vocabulary-size",
            "huge",
        ],
    )
    assert refused.exit_code == 2 and "huge" in refused.output
