import numpy as np
import pytest
import trimesh

import nphm_core.geometry.surface_metrics as surface_metrics
from nphm_core.geometry.surface_metrics import (
    SurfaceSamples,
    chamfer_l1_mm,
    compare_surfaces,
    fscore,
    normal_consistency,
    restrict,
    sample_surface,
)
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT


def unit_vectors(rng: np.random.Generator, count: int) -> np.ndarray:
    """(count, 3) directions uniform on the unit sphere."""
    directions = rng.normal(size=(count, 3))
    return directions / np.linalg.norm(directions, axis=1, keepdims=True)


def random_samples(rng: np.random.Generator, count: int) -> SurfaceSamples:
    return SurfaceSamples(points=rng.uniform(-0.1, 0.1, size=(count, 3)), normals=unit_vectors(rng, count))


def brute_force_nearest(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances (mm) and indices of nearest targets from the full (N, M) distance matrix."""
    matrix = np.linalg.norm(source[:, None, :] - target[None, :, :], axis=2)
    indices = matrix.argmin(axis=1)
    return matrix[np.arange(source.shape[0]), indices] * MM_PER_CANONICAL_UNIT, indices


def brute_force_metrics(pred: SurfaceSamples, truth: SurfaceSamples, thresholds_mm) -> dict[str, float]:
    forward_mm, forward_index = brute_force_nearest(pred.points, truth.points)
    backward_mm, backward_index = brute_force_nearest(truth.points, pred.points)
    forward_cos = np.abs((pred.normals * truth.normals[forward_index]).sum(axis=1))
    backward_cos = np.abs((truth.normals * pred.normals[backward_index]).sum(axis=1))
    metrics = {
        "chamfer_l1_mm": (forward_mm.mean() + backward_mm.mean()) / 2,
        "normal_consistency": (forward_cos.mean() + backward_cos.mean()) / 2,
    }
    for threshold in thresholds_mm:
        precision, recall = np.mean(forward_mm <= threshold), np.mean(backward_mm <= threshold)
        total = precision + recall
        metrics[f"fscore_{threshold:g}mm"] = 0.0 if total == 0 else 2 * precision * recall / total
    return metrics


def test_metrics_match_brute_force_on_random_sets(rng):
    pred, truth = random_samples(rng, 300), random_samples(rng, 170)
    thresholds = (1.0, 1.5, 5.0, 3.0)
    expected = brute_force_metrics(pred, truth, thresholds)
    result = compare_surfaces(pred, truth, thresholds)
    assert set(result) == set(expected)
    for key, value in expected.items():
        assert result[key] == pytest.approx(value, rel=1e-12), key
    # A threshold in the bulk of the distance distribution, so the F-score is non-trivial.
    assert 0.1 < result["fscore_3mm"] < 0.9 and 0.1 < result["fscore_5mm"] < 0.9
    assert chamfer_l1_mm(pred.points, truth.points) == pytest.approx(expected["chamfer_l1_mm"], rel=1e-12)
    assert normal_consistency(pred, truth) == pytest.approx(expected["normal_consistency"], rel=1e-12)
    assert fscore(pred.points, truth.points, 5.0) == pytest.approx(expected["fscore_5mm"], rel=1e-12)


def test_default_keys():
    samples = random_samples(np.random.default_rng(0), 20)
    assert set(compare_surfaces(samples, samples)) == {
        "chamfer_l1_mm",
        "normal_consistency",
        "fscore_1mm",
        "fscore_1.5mm",
        "fscore_5mm",
    }


def test_identical_samples_are_a_perfect_match(rng):
    samples = random_samples(rng, 500)
    result = compare_surfaces(samples, samples)
    assert result["chamfer_l1_mm"] == 0.0
    assert result["normal_consistency"] == pytest.approx(1.0, abs=1e-12)
    assert result["fscore_1mm"] == result["fscore_1.5mm"] == result["fscore_5mm"] == 1.0


def test_flipped_normals_keep_normal_consistency(rng):
    samples = random_samples(rng, 400)
    signs = np.where(rng.random(400) < 0.5, -1.0, 1.0)[:, None]
    flipped = SurfaceSamples(points=samples.points, normals=samples.normals * signs)
    assert normal_consistency(samples, flipped) == pytest.approx(1.0, abs=1e-12)


def test_shifted_sphere_chamfer_is_half_the_shift(rng):
    # For p on a sphere of radius r, the distance to the same sphere shifted by d is
    # | ||p - d e_x|| - r |. With u = cos(angle to e_x) uniform on [-1, 1] and
    # s = sqrt(r^2 + d^2 - 2 r d u), the mean is 1/(2 r d) * int_{r-d}^{r+d} |s - r| s ds
    # = 1/(2 r d) * ((r d^2/2 + d^3/3) + (r d^2/2 - d^3/3)) = d / 2, in both directions.
    radius, shift, count = 0.5, 0.1, 50_000
    first = radius * unit_vectors(rng, count)
    second = radius * unit_vectors(rng, count) + np.array([shift, 0.0, 0.0])
    expected_mm = shift / 2 * MM_PER_CANONICAL_UNIT
    # Finite sampling only lengthens nearest-neighbour distances (~0.8% here).
    assert chamfer_l1_mm(first, second) == pytest.approx(expected_mm, rel=0.03)


def test_concentric_spheres(rng):
    # Same directions on both spheres: each point's nearest neighbour is its radial partner,
    # exactly delta away (every other point on the outer sphere is farther).
    radius, delta_mm = 0.5, 1.2
    directions = unit_vectors(rng, 4000)
    inner = SurfaceSamples(points=radius * directions, normals=directions)
    outer = SurfaceSamples(points=(radius + delta_mm / MM_PER_CANONICAL_UNIT) * directions, normals=directions)
    result = compare_surfaces(inner, outer, thresholds_mm=(1.0, 1.5, 5.0))
    assert result["chamfer_l1_mm"] == pytest.approx(delta_mm, rel=1e-9)
    assert result["normal_consistency"] == pytest.approx(1.0, abs=1e-12)
    assert result["fscore_1mm"] == 0.0
    assert result["fscore_1.5mm"] == 1.0
    assert result["fscore_5mm"] == 1.0


def test_restrict_keeps_masked_rows(rng):
    samples = random_samples(rng, 50)
    mask = samples.points[:, 0] > 0
    kept = restrict(samples, mask)
    np.testing.assert_array_equal(kept.points, samples.points[mask])
    np.testing.assert_array_equal(kept.normals, samples.normals[mask])
    with pytest.raises(ValueError):
        restrict(samples, np.ones(49, dtype=bool))


def test_bad_inputs_raise(rng):
    points = rng.normal(size=(10, 3))
    with pytest.raises(ValueError, match="empty"):
        chamfer_l1_mm(np.zeros((0, 3)), points)
    with pytest.raises(ValueError, match="non-finite"):
        fscore(points, np.full((4, 3), np.nan), 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        SurfaceSamples(points=points, normals=np.full((10, 3), np.inf))
    with pytest.raises(ValueError):
        chamfer_l1_mm(points[:, :2], points)
    empty = restrict(random_samples(rng, 5), np.zeros(5, dtype=bool))
    with pytest.raises(ValueError, match="empty"):
        compare_surfaces(empty, random_samples(rng, 5))


def two_triangles_and_a_degenerate_one():
    """Triangle A (area 1.5, z=0), triangle B (area 0.5, z=1), a zero-area face at z=5."""
    vertices = np.array(
        [
            [0, 0, 0], [3, 0, 0], [0, 1, 0],
            [0, 0, 1], [1, 0, 1], [0, 1, 1],
            [0, 0, 5], [1, 0, 5], [2, 0, 5],
        ],
        dtype=np.float64,
    )
    faces = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    return vertices, faces


def test_sample_surface_is_uniform_by_area(rng):
    vertices, faces = two_triangles_and_a_degenerate_one()
    samples = sample_surface(vertices, faces, 40_000, rng)
    on_a = samples.points[:, 2] == 0.0
    on_b = samples.points[:, 2] == 1.0
    assert not np.any(samples.points[:, 2] == 5.0)
    assert np.all(on_a | on_b)
    # Area ratio 3:1; binomial standard deviation of the share is ~0.002.
    assert on_a.mean() == pytest.approx(0.75, abs=0.01)
    # Uniform within a triangle: the sample mean is its centroid.
    np.testing.assert_allclose(samples.points[on_a].mean(axis=0), vertices[faces[0]].mean(axis=0), atol=0.02)
    np.testing.assert_allclose(samples.normals, np.broadcast_to([0.0, 0.0, 1.0], samples.normals.shape))


def test_sample_surface_respects_face_mask(rng):
    vertices, faces = two_triangles_and_a_degenerate_one()
    samples = sample_surface(vertices, faces, 500, rng, face_mask=np.array([False, True, True]))
    assert np.all(samples.points[:, 2] == 1.0)
    with pytest.raises(ValueError, match="area"):
        sample_surface(vertices, faces, 10, rng, face_mask=np.array([False, False, True]))
    with pytest.raises(ValueError):
        sample_surface(vertices, faces, 10, rng, face_mask=np.array([True, False]))


def test_sample_surface_points_lie_on_the_mesh(rng):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    samples = sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.faces), 2000, rng)
    assert len(samples) == 2000
    _, distance, face_ids = trimesh.proximity.closest_point(mesh, samples.points)
    assert distance.max() < 1e-9
    np.testing.assert_allclose(np.linalg.norm(samples.normals, axis=1), 1.0, atol=1e-12)
    # Each normal is its face's outward normal (the closest face, up to ties on shared edges).
    cos = np.einsum("ij,ij->i", samples.normals, mesh.face_normals[face_ids])
    assert np.median(cos) == pytest.approx(1.0, abs=1e-9)
    assert np.all(np.einsum("ij,ij->i", samples.normals, samples.points) > 0)


def test_compare_surfaces_builds_one_tree_per_direction(rng, monkeypatch):
    built = []

    class CountingTree(surface_metrics.cKDTree):
        def __init__(self, data, *args, **kwargs):
            built.append(len(data))
            super().__init__(data, *args, **kwargs)

    monkeypatch.setattr(surface_metrics, "cKDTree", CountingTree)
    compare_surfaces(random_samples(rng, 30), random_samples(rng, 20), thresholds_mm=(1.0, 2.0, 3.0, 4.0))
    assert sorted(built) == [20, 30]
