"""RANSAC (OpenCV USAC) verification on synthetic scenes with a known transform."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from synthetic_matches import (
    DB_SIZE,
    PERSPECTIVE,
    SIMILARITY,
    assert_recovers,
    corner_error,
    make_scene,
    verify_words,
)

from viewfinder.service.search.hough import pose_peak
from viewfinder.service.search.ransac import RansacOptions, verify_ransac
from viewfinder.service.search.verification import VerificationOptions


@pytest.mark.parametrize("truth", [SIMILARITY, PERSPECTIVE], ids=["similarity", "perspective"])
@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_transform_under_half_outliers(truth: np.ndarray, seed: int) -> None:
    scene = make_scene(truth, seed)
    result = verify_ransac(
        scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, RansacOptions()
    )
    assert_recovers(result, scene, truth)


def test_affine_model_on_similarity() -> None:
    scene = make_scene(SIMILARITY, 2)
    for refine in (False, True):
        options = RansacOptions(model="affine", refine=refine)
        result = verify_ransac(
            scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, options
        )
        assert result.query_from_db is not None
        assert corner_error(result.query_from_db, SIMILARITY) < 1.0
        if not refine:
            np.testing.assert_allclose(result.query_from_db[2], [0.0, 0.0, 1.0])


def test_through_verify() -> None:
    scene = make_scene(PERSPECTIVE, 3)
    result = verify_words(
        "ransac",
        scene.query_keypoints,
        scene.query_words,
        scene.db_keypoints,
        scene.db_words,
        DB_SIZE,
    )
    assert result.query_from_db is not None
    assert corner_error(result.query_from_db, PERSPECTIVE) < 1.0
    assert result.inliers.shape == (len(scene.matches),)


@pytest.mark.parametrize(("model", "num"), [("homography", 3), ("affine", 2), ("homography", 0)])
def test_too_few_matches_is_no_model(model: str, num: int) -> None:
    scene = make_scene(SIMILARITY, 4, num=20, outlier_fraction=0.0)
    matches = scene.matches[:num]
    result = verify_ransac(
        scene.query_keypoints, scene.db_keypoints, matches, DB_SIZE, RansacOptions(model=model)
    )
    assert result.num_inliers == 0 and result.query_from_db is None
    assert result.inliers.shape == (num,) and not result.inliers.any()


def test_degenerate_points_are_no_model() -> None:
    # Every db keypoint at the same place: no transform is determined.
    keypoints = np.tile(np.array([[100.0, 100.0, 5.0, 0.0]], np.float32), (30, 1))
    matches = np.c_[np.arange(30), np.arange(30)].astype(np.int32)
    for model in ("homography", "affine"):
        result = verify_ransac(keypoints, keypoints, matches, DB_SIZE, RansacOptions(model=model))
        assert result.num_inliers == 0 and result.query_from_db is None


def test_all_random_matches_stay_below_min_inliers() -> None:
    scene = make_scene(SIMILARITY, 5, num=500, outlier_fraction=1.0)
    result = verify_ransac(
        scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, RansacOptions()
    )
    assert result.num_inliers < VerificationOptions().min_inliers


def test_unknown_model_is_misuse() -> None:
    with pytest.raises(ValueError):
        RansacOptions(model="similarity")


def test_the_affine_fallback_verifies_what_a_folded_homography_loses() -> None:
    """7 % true matches: MAGSAC's 8-dof samples mostly fold into implausible homographies,
    the 6-dof affine fallback finds the object, and what it finds is the true transform."""
    without = with_fallback = seeded = 0
    for seed in range(30):
        scene = make_scene(SIMILARITY, seed, num=200, outlier_fraction=0.93)
        plain = verify_ransac(
            scene.query_keypoints,
            scene.db_keypoints,
            scene.matches,
            DB_SIZE,
            RansacOptions(affine_fallback=False),
        )
        # Seeded with the fullest pose bin's matches, as `verify_matches` does after its prefilter.
        peak = pose_peak(scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE)
        from_peak = verify_ransac(
            scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, fallback_seed=peak
        )
        seeded += from_peak.num_inliers >= 8
        result = verify_ransac(scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE)
        without += plain.num_inliers >= 8
        if result.num_inliers >= 8:
            with_fallback += 1
            # Its inliers are the true matches, and it puts the object where it is.
            assert result.inliers[~scene.is_inlier].sum() <= 2
            centre = np.array([DB_SIZE[0] / 2, DB_SIZE[1] / 2, 1.0])
            found, truth = result.query_from_db @ centre, SIMILARITY @ centre
            assert np.linalg.norm(found[:2] / found[2] - truth[:2]) < 10.0
    assert with_fallback >= without + 10 and seeded >= without + 10


def test_a_weak_homography_gives_way_to_the_pose_bins_affine_map() -> None:
    """10 % true matches: MAGSAC often settles on a plausible homography that keeps only a
    few of them. Seeded with the fullest pose bin, the affine map fitted there keeps most
    of them, and the verification keeps whichever model has more inliers: never fewer than
    the homography alone."""
    weak = recovered = 0
    for seed in range(40):
        scene = make_scene(SIMILARITY, seed, num=200, outlier_fraction=0.9)
        true = int(scene.is_inlier.sum())
        args = (scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE)
        plain = verify_ransac(*args, RansacOptions(affine_fallback=False))
        seeded = verify_ransac(*args, fallback_seed=pose_peak(*args))
        assert seeded.num_inliers >= plain.num_inliers
        if plain.query_from_db is not None and plain.num_inliers < 0.5 * true:
            weak += 1
            recovered += seeded.num_inliers >= 0.8 * true
    assert weak >= 5 and recovered == weak


#: A floor seen at a grazing angle: the far side shrinks to about half.
GRAZING = np.array([[1.0, 0.3, 0.0], [0.0, 1.2, 0.0], [0.0, 3e-3, 1.0]])


def test_the_pose_bin_is_refitted_with_a_homography_first() -> None:
    """10 % true matches under a strong perspective, 1 px noise: the homography over all
    matches folds, and an affine map over the fullest pose bin leaves too many of the bin's
    matches beyond the threshold for its polishing to recover. A homography fitted to the
    bin itself keeps them, so each scene verifies with the true transform."""
    verified = 0
    for seed in range(30):
        scene = make_scene(GRAZING, seed, num=300, outlier_fraction=0.9)
        noisy = scene.query_keypoints.copy()
        noise = np.random.default_rng(seed + 100).normal(0.0, 1.0, (len(noisy), 2))
        noisy[:, :2] += noise.astype(np.float32)
        args = (noisy, scene.db_keypoints, scene.matches, DB_SIZE)
        plain = verify_ransac(*args, RansacOptions(affine_fallback=False))
        seeded = verify_ransac(*args, fallback_seed=pose_peak(*args))
        assert seeded.num_inliers >= plain.num_inliers
        if seeded.num_inliers >= 12 and corner_error(seeded.query_from_db, GRAZING) < 5.0:
            verified += 1
    assert verified == 30


def test_a_small_pose_bin_caps_the_sampling_and_its_refit_still_finds_the_object() -> None:
    """A fifth of the matches true, the fullest pose bin under `small_bin` matches: the sampling is
    capped at `small_bin_iters` iterations (one iteration over every match finds nothing, where
    10 000 find the object), a bin at least `small_bin` large is not, and with the default
    cap every scene that the uncapped search verifies still verifies, with at least 80 % of
    its inliers."""
    capped = uncapped = default = 0
    for seed in range(20):
        scene = make_scene(SIMILARITY, seed, num=60, outlier_fraction=0.78)
        args = (scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE)
        peak = pose_peak(*args)
        assert 12 <= peak.size < RansacOptions().small_bin
        alone = RansacOptions(affine_fallback=False, small_bin_iters=1)
        capped += verify_ransac(*args, alone, fallback_seed=peak).num_inliers >= 12
        large = replace(alone, small_bin=peak.size)  # the bin is not smaller: no cap
        full = verify_ransac(*args, replace(alone, small_bin=0), fallback_seed=peak)
        assert verify_ransac(*args, large, fallback_seed=peak).num_inliers == full.num_inliers
        uncapped += full.num_inliers >= 12
        everything = verify_ransac(*args, RansacOptions(small_bin=0), fallback_seed=peak)
        found = verify_ransac(*args, fallback_seed=peak)
        if everything.num_inliers >= 12:
            default += found.num_inliers >= 12
            assert found.num_inliers >= 0.8 * everything.num_inliers
    assert capped <= 2 and uncapped == 20 and default == 20


def test_a_small_bin_of_chance_agreement_ends_before_the_fits_on_every_match() -> None:
    """A fifth of the matches true, but the pose bin given holds 20 false matches: their short
    fits keep fewer than `gate_inliers` matches, so the candidate gets no model, where the
    fits on every match (the gate off) find the object; a bin of `gate_bin` matches is not
    gated."""
    for seed in range(5):
        scene = make_scene(SIMILARITY, seed, num=150, outlier_fraction=0.8)
        args = (scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE)
        chance = np.flatnonzero(~scene.is_inlier)[:20]
        gated = verify_ransac(*args, fallback_seed=chance)
        assert gated.num_inliers == 0 and gated.query_from_db is None
        off = verify_ransac(*args, RansacOptions(gate_bin=0), fallback_seed=chance)
        assert_recovers(off, scene, SIMILARITY)
        large = verify_ransac(*args, RansacOptions(gate_bin=20), fallback_seed=chance)
        assert large.num_inliers == off.num_inliers
        np.testing.assert_array_equal(large.inliers, off.inliers)


@pytest.mark.parametrize("truth", [SIMILARITY, PERSPECTIVE], ids=["similarity", "perspective"])
def test_a_true_small_bin_passes_the_gate_with_the_result_of_no_gate(truth: np.ndarray) -> None:
    """The fullest pose bin of a scene whose matches are a fifth true holds fewer than
    `gate_bin` matches, most of them true: the short fits keep enough, and the result is
    exactly that of the fits without the gate."""
    for seed in range(10):
        scene = make_scene(truth, seed, num=60, outlier_fraction=0.78)
        args = (scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE)
        peak = pose_peak(*args)
        assert peak.size < RansacOptions().gate_bin
        gated = verify_ransac(*args, fallback_seed=peak)
        off = verify_ransac(*args, RansacOptions(gate_bin=0), fallback_seed=peak)
        assert gated.num_inliers == off.num_inliers >= 12
        np.testing.assert_array_equal(gated.query_from_db, off.query_from_db)


def test_a_negative_small_bin_or_no_iteration_is_misuse() -> None:
    for bad in (
        {"small_bin": -1},
        {"small_bin_iters": 0},
        {"gate_bin": -1},
        {"gate_inliers": -1},
        {"gate_iters": 0},
    ):
        with pytest.raises(ValueError):
            RansacOptions(**bad)
