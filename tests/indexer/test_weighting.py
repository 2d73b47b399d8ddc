"""tf-idf weighting: idf, the stop list, the frozen idf, tf power, bags of words and norms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from viewfinder.indexer.weighting import (
    WeightingOptions,
    bag_of_words,
    frozen_idf,
    idf,
    image_norms,
    scored_words,
    term_weights,
    vector_norms,
)


def test_idf_is_log_of_images_over_df():
    got = idf(np.array([1, 2, 5, 10]), 10)
    np.testing.assert_allclose(got, [math.log(10), math.log(5), math.log(2), 0.0])
    assert got.dtype == np.float64


def test_idf_of_unseen_words_is_zero():
    np.testing.assert_array_equal(idf(np.array([0, 0]), 7), [0.0, 0.0])


def test_idf_is_never_negative():
    """df above N happens transiently (replaced images counted twice); weight 0, not < 0."""
    np.testing.assert_array_equal(idf(np.array([12, 11]), 10), [0.0, 0.0])


def test_idf_of_an_empty_index():
    np.testing.assert_array_equal(idf(np.array([1, 0]), 0), [0.0, 0.0])
    assert idf(np.zeros(0, np.int64), 5).shape == (0,)


def test_scored_words_are_present_and_not_too_frequent():
    df = np.array([0, 1, 5, 6, 10, 200])
    # The limit is the larger of stop_fraction · N and stop_min_df.
    np.testing.assert_array_equal(
        scored_words(df, 100, WeightingOptions(stop_fraction=0.05, stop_min_df=5)),
        [False, True, True, False, False, False],
    )
    np.testing.assert_array_equal(
        scored_words(df, 200, WeightingOptions(stop_fraction=0.05, stop_min_df=5)),
        [False, True, True, True, True, False],
    )
    # The defaults keep every present word of a small index (no stop list there).
    np.testing.assert_array_equal(
        scored_words(np.array([0, 3, 8]), 8, WeightingOptions()), [False, True, True]
    )


def test_frozen_idf_is_idf_without_stop_words():
    df = np.array([0, 1, 2, 3, 4])
    options = WeightingOptions(
        stop_fraction=0.5, stop_min_df=0
    )  # df above 2 of 4 images: stop words
    got = frozen_idf(df, 4, options)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, [0.0, math.log(4), math.log(2), 0.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(frozen_idf(df, 4, WeightingOptions()), idf(df, 4), rtol=1e-6)
    assert frozen_idf(np.zeros(3, np.int64), 0, WeightingOptions()).tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("power", [1.0, 0.5])
def test_image_norms_weight_the_bag_of_words(power):
    words = np.array([2, 0, 2, 2, 3, 0], np.int32)
    word_idf = np.array([1.5, 9.0, 0.5, 0.0], np.float32)  # word 1 is absent, word 3 a stop word
    options = WeightingOptions(tf_power=power)
    v = np.array([2.0, 3.0, 1.0]) ** power * np.array([1.5, 0.5, 0.0])
    l1, l2 = image_norms(words, word_idf, options)
    assert l1 == pytest.approx(np.abs(v).sum()) and l2 == pytest.approx(np.linalg.norm(v))
    assert image_norms(words, word_idf, options) == vector_norms(
        np.array([2, 3, 1]), np.array([1.5, 0.5, 0.0]), options
    )
    assert image_norms(np.zeros(0, np.int32), word_idf, options) == (0.0, 0.0)


@pytest.mark.parametrize("power", [1.0, 0.5, 0.25, 0.0])
def test_term_weights_are_tf_to_the_power(power):
    tf = np.array([1, 2, 3, 9, 100])
    np.testing.assert_allclose(
        term_weights(tf, WeightingOptions(tf_power=power)), tf.astype(float) ** power
    )
    assert term_weights(tf, WeightingOptions(tf_power=power)).dtype == np.float64


def test_term_weights_accept_uint16_counts():
    tf = np.array([65535, 4], np.uint16)
    np.testing.assert_allclose(term_weights(tf, WeightingOptions(tf_power=1.0)), [65535.0, 4.0])
    np.testing.assert_allclose(
        term_weights(tf, WeightingOptions(tf_power=0.5)), [math.sqrt(65535), 2.0]
    )


def test_bag_of_words():
    words, tf = bag_of_words(np.array([5, 3, 5, 5, 9, 3], np.int32))
    assert words.tolist() == [3, 5, 9] and tf.tolist() == [2, 3, 1]
    assert words.dtype == np.int64 and tf.dtype == np.int64
    empty_words, empty_tf = bag_of_words(np.zeros(0, np.int32))
    assert empty_words.size == empty_tf.size == 0


@pytest.mark.parametrize("power", [1.0, 0.5])
def test_vector_norms(power):
    tf = np.array([1, 4, 9])
    word_idf = np.array([2.0, 0.5, 0.0])
    v = tf.astype(float) ** power * word_idf
    l1, l2 = vector_norms(tf, word_idf, WeightingOptions(tf_power=power))
    assert l1 == pytest.approx(np.abs(v).sum()) and l2 == pytest.approx(np.linalg.norm(v))
    assert isinstance(l1, float) and isinstance(l2, float)


def test_vector_norms_of_nothing():
    assert vector_norms(np.zeros(0), np.zeros(0), WeightingOptions()) == (0.0, 0.0)


def test_options_round_trip_through_json():
    options = WeightingOptions(tf_power=0.3, stop_fraction=0.2, stop_min_df=7)
    assert WeightingOptions.from_json(options.to_json()) == options
    # Options recorded before the stop list existed read with its defaults.
    assert WeightingOptions.from_json('{"tf_power": 0.3}') == WeightingOptions(tf_power=0.3)
    assert WeightingOptions.from_json(None) == WeightingOptions()
    assert WeightingOptions.from_json("") == WeightingOptions()
    assert WeightingOptions().tf_power == 0.5
