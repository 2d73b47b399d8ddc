"""tf-idf weighting: idf, tf power, bags of words and norms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from indexer.weighting import WeightingOptions, bag_of_words, idf, term_weights, vector_norms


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


@pytest.mark.parametrize("power", [1.0, 0.5, 0.25, 0.0])
def test_term_weights_are_tf_to_the_power(power):
    tf = np.array([1, 2, 3, 9, 100])
    np.testing.assert_allclose(term_weights(tf, WeightingOptions(tf_power=power)), tf.astype(float) ** power)
    assert term_weights(tf, WeightingOptions(tf_power=power)).dtype == np.float64


def test_term_weights_accept_uint16_counts():
    tf = np.array([65535, 4], np.uint16)
    np.testing.assert_allclose(term_weights(tf, WeightingOptions(tf_power=1.0)), [65535.0, 4.0])
    np.testing.assert_allclose(term_weights(tf, WeightingOptions(tf_power=0.5)), [math.sqrt(65535), 2.0])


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
    options = WeightingOptions(tf_power=0.3)
    assert WeightingOptions.from_json(options.to_json()) == options
    assert WeightingOptions.from_json(None) == WeightingOptions()
    assert WeightingOptions.from_json("") == WeightingOptions()
    assert WeightingOptions().tf_power == 0.5
