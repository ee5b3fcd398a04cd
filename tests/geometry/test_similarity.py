import numpy as np
import pytest
from conftest import random_rotation

from nphm_core.geometry.angles import rotation_angle_deg
from nphm_core.geometry.similarity import Similarity, robust_umeyama, umeyama


@pytest.mark.parametrize("trial", range(20))
def test_umeyama_recovers_random_similarity(trial):
    rng = np.random.default_rng(trial)
    source = rng.normal(size=(30, 3)) * [80, 100, 60]
    truth = Similarity(rng.uniform(0.001, 10.0), random_rotation(rng), rng.normal(size=3) * 50)
    estimate = umeyama(source, truth.apply(source))
    assert estimate.scale == pytest.approx(truth.scale, rel=1e-9)
    np.testing.assert_allclose(estimate.rotation, truth.rotation, atol=1e-9)
    np.testing.assert_allclose(estimate.translation, truth.translation, atol=1e-7 * max(1, np.abs(truth.translation).max()))


def test_umeyama_refuses_reflection(rng):
    source = rng.normal(size=(40, 3))
    mirrored = source * [-1, 1, 1]
    estimate = umeyama(source, mirrored)
    assert np.linalg.det(estimate.rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(estimate.rotation @ estimate.rotation.T, np.eye(3), atol=1e-12)
    # The best proper fit of a mirror image cannot be exact.
    assert np.linalg.norm(estimate.apply(source) - mirrored, axis=1).mean() > 0.1


def test_weighted_umeyama_ignores_zero_weight_points(rng):
    source = rng.normal(size=(20, 3))
    truth = Similarity(2.0, random_rotation(rng), np.array([1.0, 2.0, 3.0]))
    target = truth.apply(source)
    target[:3] += 100.0
    weights = np.ones(20)
    weights[:3] = 0.0
    estimate = umeyama(source, target, weights)
    np.testing.assert_allclose(estimate.rotation, truth.rotation, atol=1e-9)


def test_robust_umeyama_rejects_gross_outliers(rng):
    source = rng.normal(size=(48, 3)) * 40
    truth = Similarity(0.004, random_rotation(rng), rng.normal(size=3))
    target = truth.apply(source) + rng.normal(scale=1e-4, size=(48, 3))
    outliers = rng.choice(48, 8, replace=False)
    target[outliers] += rng.normal(scale=0.2, size=(8, 3))
    fit = robust_umeyama(source, target, inlier_distance=0.01, iterations=20, min_inliers=8)
    assert not fit.inliers[outliers].any()
    assert fit.inliers.sum() == 40
    angle = rotation_angle_deg(fit.transform.rotation @ truth.rotation.T)
    assert angle < 0.05
    plain = umeyama(source, target)
    plain_angle = rotation_angle_deg(plain.rotation @ truth.rotation.T)
    assert plain_angle > 5 * angle


def test_robust_umeyama_fails_when_too_few_inliers(rng):
    source = rng.normal(size=(10, 3))
    target = rng.normal(size=(10, 3)) * 10
    with pytest.raises(ValueError, match="landmarks fit within"):
        robust_umeyama(source, target, inlier_distance=1e-3, iterations=10, min_inliers=8)


def test_then_applies_one_similarity_after_the_other(rng):
    first = Similarity(0.004, random_rotation(rng), rng.normal(size=3))
    after = Similarity(1.0, random_rotation(rng), rng.normal(size=3))
    points = rng.normal(size=(50, 3)) * 100.0
    np.testing.assert_allclose(first.then(after).apply(points), after.apply(first.apply(points)), atol=1e-12)
