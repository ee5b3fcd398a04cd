"""Marching-cubes extraction of SDFs: dense correctness, and coarse-to-fine == dense."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from nphm_core.models.marching import ExtractedMesh, extract_mesh, extract_mesh_dense, grid_points

CUBE_MIN = (-1.0, -1.0, -1.0)
CUBE_MAX = (1.0, 1.0, 1.0)


# Analytic SDFs, all 1-Lipschitz, computed in float64 and returned as float32.

def sphere_sdf(points: np.ndarray, centre=(0.0, 0.0, 0.0), radius: float = 0.5) -> np.ndarray:
    return (np.linalg.norm(points.astype(np.float64) - centre, axis=1) - radius).astype(np.float32)


def spheres_union_sdf(points: np.ndarray) -> np.ndarray:
    """Five spheres from 0.45 down to 0.04 in radius, the smallest under a coarse cell."""
    centres = np.array([[0.1, -0.2, 0.0], [-0.45, 0.35, 0.2], [0.5, 0.45, -0.3], [-0.2, -0.6, 0.4], [0.62, -0.55, 0.5]])
    radii = np.array([0.45, 0.25, 0.15, 0.08, 0.04])
    distances = np.linalg.norm(points.astype(np.float64)[:, None, :] - centres[None], axis=2) - radii
    return distances.min(axis=1).astype(np.float32)


def thin_box_sdf(points: np.ndarray) -> np.ndarray:
    """Exact SDF of a 1.2 x 0.7 x 0.06 box, about two fine cells thick at resolution 65."""
    q = np.abs(points.astype(np.float64)) - np.array([0.6, 0.35, 0.03])
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return (outside + np.minimum(q.max(axis=1), 0.0)).astype(np.float32)


def thin_ellipsoid_sdf(points: np.ndarray) -> np.ndarray:
    """min(r) * (|R p / r| - 1) of a tilted 0.7 x 0.4 x 0.05 ellipsoid: 1-Lipschitz, same zero set."""
    radii = np.array([0.7, 0.4, 0.05])
    angle = 0.4
    rotation = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(angle), -np.sin(angle)], [0.0, np.sin(angle), np.cos(angle)]])
    local = points.astype(np.float64) @ rotation
    return (radii.min() * (np.linalg.norm(local / radii, axis=1) - 1.0)).astype(np.float32)


def rounded_box_sdf(points: np.ndarray) -> np.ndarray:
    """Exact SDF of a 0.9 x 0.6 x 0.5 box with edges rounded by 0.12."""
    q = np.abs(points.astype(np.float64)) - (np.array([0.45, 0.3, 0.25]) - 0.12)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return (outside + np.minimum(q.max(axis=1), 0.0) - 0.12).astype(np.float32)


def assert_same_mesh(actual: ExtractedMesh, expected: ExtractedMesh) -> None:
    assert actual.faces.shape == expected.faces.shape
    np.testing.assert_array_equal(actual.faces, expected.faces)
    np.testing.assert_array_equal(actual.vertices, expected.vertices)


def test_grid_points_lattice():
    points = grid_points((-1.0, -2.0, 0.0), (1.0, 2.0, 3.0), 5)
    assert points.shape == (5, 5, 5, 3) and points.dtype == np.float32
    np.testing.assert_array_equal(points[0, 0, 0], [-1.0, -2.0, 0.0])
    np.testing.assert_array_equal(points[-1, -1, -1], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(points[1, 2, 3], [-0.5, 0.0, 2.25])


def test_dense_sphere_on_surface_outward_and_watertight():
    mesh = extract_mesh_dense(sphere_sdf, CUBE_MIN, CUBE_MAX, 65)
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
    assert mesh.evaluations == 65**3
    spacing = 2.0 / 64
    # Linear interpolation of |p| - r on an edge is off the sphere by at most ~h^2 / r.
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - 0.5).max() < spacing**2 / 0.5
    # skimage shares vertices between cells, so no merging is needed (merging by position
    # would fold the degenerate triangles at the lattice points lying exactly on the sphere).
    surface = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert surface.is_watertight
    assert surface.volume == pytest.approx(4.0 / 3.0 * np.pi * 0.5**3, rel=0.01)
    corners = mesh.vertices[mesh.faces]
    area_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    outward = np.einsum("ij,ij->i", area_normals, corners.mean(axis=1))
    degenerate = np.linalg.norm(area_normals, axis=1) < 1e-12  # collapsed onto an exact zero
    assert (outward[~degenerate] > 0).all() and degenerate.mean() < 0.05


def test_dense_anisotropic_bounds_world_coordinates():
    centre = np.array([0.3, -0.4, 1.2])
    mesh = extract_mesh_dense(lambda p: sphere_sdf(p, centre, 0.35), (-0.2, -1.0, 0.7), (0.8, 0.3, 1.6), 41)
    assert np.abs(np.linalg.norm(mesh.vertices - centre, axis=1) - 0.35).max() < 2e-3
    assert trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).volume > 0


SHAPES = {
    "sphere": sphere_sdf,
    "spheres_union": spheres_union_sdf,
    "thin_box": thin_box_sdf,
    "thin_ellipsoid": thin_ellipsoid_sdf,
    "rounded_box": rounded_box_sdf,
}


@pytest.mark.parametrize("resolution, coarse_resolution", [(65, 17), (65, 5), (129, 33)])
@pytest.mark.parametrize("shape", SHAPES)
def test_coarse_to_fine_equals_dense(shape, resolution, coarse_resolution):
    sdf = SHAPES[shape]
    dense = extract_mesh_dense(sdf, CUBE_MIN, CUBE_MAX, resolution)
    refined = extract_mesh(sdf, CUBE_MIN, CUBE_MAX, resolution, coarse_resolution=coarse_resolution)
    assert len(dense.faces) > 0
    assert_same_mesh(refined, dense)
    assert refined.evaluations < dense.evaluations


def test_coarse_to_fine_equals_dense_with_exact_zeros_and_anisotropic_bounds():
    # r = 0.5 on [-1, 1] with spacing 1/32 puts lattice points exactly on the surface.
    assert np.count_nonzero(sphere_sdf(grid_points(CUBE_MIN, CUBE_MAX, 65).reshape(-1, 3)) == 0) > 0
    assert_same_mesh(
        extract_mesh(sphere_sdf, CUBE_MIN, CUBE_MAX, 65), extract_mesh_dense(sphere_sdf, CUBE_MIN, CUBE_MAX, 65)
    )
    low, high = (-0.9, -1.1, -0.7), (0.8, 0.9, 0.75)
    assert_same_mesh(
        extract_mesh(spheres_union_sdf, low, high, 65, coarse_resolution=9),
        extract_mesh_dense(spheres_union_sdf, low, high, 65),
    )


def test_coarse_to_fine_saves_evaluations_on_sphere():
    refined = extract_mesh(sphere_sdf, CUBE_MIN, CUBE_MAX, 129)
    # Measured 19.2x (111,701 of 2,146,689 points; 12.4x before the final level was traced).
    assert 129**3 / refined.evaluations > 15.0


def test_coarse_to_fine_finds_sphere_inside_one_coarse_cell():
    # Radius 0.03 at the centre of a coarse cell of side 0.5: no coarse point is near it.
    def tiny_sphere(points):
        return sphere_sdf(points, (0.25, 0.25, 0.25), 0.03)

    dense = extract_mesh_dense(tiny_sphere, CUBE_MIN, CUBE_MAX, 129)
    assert len(dense.faces) > 0
    assert_same_mesh(extract_mesh(tiny_sphere, CUBE_MIN, CUBE_MAX, 129, coarse_resolution=5), dense)
    # Control: with the Lipschitz constant under-estimated the pruning drops the sphere.
    missed = extract_mesh(tiny_sphere, CUBE_MIN, CUBE_MAX, 129, coarse_resolution=5, lipschitz=0.5)
    assert len(missed.faces) == 0


def test_tracing_misses_only_detached_pieces_that_separate_no_coarser_points():
    # The last-but-one lattice (65 points, spacing 1/32) has a cell centred on c; a sphere
    # of radius 0.02 around c holds no point of it (the nearest is sqrt(3)/64 = 0.027
    # away) but holds c itself, a point of the final lattice: dense meshes it, tracing
    # cannot seed it. Beside a large sphere, that one is still meshed as dense meshes it.
    centre = np.array([0.25, 0.25, 0.25]) + 1.0 / 64

    def bubble(points):
        return sphere_sdf(points, centre, 0.02)

    assert len(extract_mesh_dense(bubble, CUBE_MIN, CUBE_MAX, 129).faces) > 0
    assert len(extract_mesh(bubble, CUBE_MIN, CUBE_MAX, 129, coarse_resolution=5).faces) == 0

    def bubble_and_sphere(points):
        return np.minimum(bubble(points), sphere_sdf(points, (-0.3, -0.2, -0.1), 0.4))

    # A detached sheet 0.01 thick between two planes of that lattice, across the whole box.
    def sheet(points):
        q = np.abs(points.astype(np.float64) - [1.0 / 64, 0.0, 0.0]) - [0.005, 0.5, 0.5]
        return (np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)).astype(np.float32)

    assert len(extract_mesh_dense(sheet, CUBE_MIN, CUBE_MAX, 129).faces) > 10000
    assert len(extract_mesh(sheet, CUBE_MIN, CUBE_MAX, 129, coarse_resolution=33).faces) == 0

    dense = extract_mesh_dense(bubble_and_sphere, CUBE_MIN, CUBE_MAX, 129)
    traced = extract_mesh(bubble_and_sphere, CUBE_MIN, CUBE_MAX, 129, coarse_resolution=5)
    large_only = extract_mesh_dense(lambda p: sphere_sdf(p, (-0.3, -0.2, -0.1), 0.4), CUBE_MIN, CUBE_MAX, 129)
    assert len(dense.faces) > len(large_only.faces)
    assert_same_mesh(traced, large_only)


def test_tracing_follows_the_surface_out_of_the_seed_cells():
    # The tilted thin ellipsoid leaves the mixed cells of the 65-lattice in places: the
    # closure needs a second round of evaluations there (one sdf call per round).
    calls = []

    def counting_ellipsoid(points):
        calls.append(len(points))
        return thin_ellipsoid_sdf(points)

    traced = extract_mesh(counting_ellipsoid, CUBE_MIN, CUBE_MAX, 129, coarse_resolution=33, batch_points=10**7)
    assert len(calls) >= 4  # the 33-lattice, the 65-level band, then at least two rounds
    assert_same_mesh(traced, extract_mesh_dense(thin_ellipsoid_sdf, CUBE_MIN, CUBE_MAX, 129))


def test_coarse_to_fine_single_level_is_dense():
    refined = extract_mesh(sphere_sdf, CUBE_MIN, CUBE_MAX, 33, coarse_resolution=33)
    assert refined.evaluations == 33**3
    assert_same_mesh(refined, extract_mesh_dense(sphere_sdf, CUBE_MIN, CUBE_MAX, 33))


def _mlp_sdf():
    """Sphere plus a small random MLP, and an upper bound on its Lipschitz constant.

    Computed in float64 then rounded to float32: CPU float32 matmuls differ in the last bit
    with the batch size, and the comparison with dense needs identical values per point.
    """
    generator = torch.Generator().manual_seed(3)
    linears = [torch.nn.Linear(3, 32), torch.nn.Linear(32, 32), torch.nn.Linear(32, 1)]
    softplus = torch.nn.Softplus(beta=8)
    mlp = torch.nn.Sequential(linears[0], softplus, linears[1], softplus, linears[2]).double()
    with torch.no_grad():
        for parameter in mlp.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=generator, dtype=torch.float64) * 0.5)
    amplitude = 0.02
    # Softplus is 1-Lipschitz, so the product of spectral norms bounds the MLP's constant.
    mlp_lipschitz = np.prod([torch.linalg.matrix_norm(linear.weight, ord=2).item() for linear in linears])

    def sdf(points: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            p = torch.from_numpy(points.astype(np.float64))
            values = p.norm(dim=1) - 0.55 + amplitude * mlp(p)[:, 0]
        return values.numpy().astype(np.float32)

    return sdf, 1.0 + amplitude * mlp_lipschitz


def test_coarse_to_fine_equals_dense_on_mlp_sdf():
    sdf, lipschitz_bound = _mlp_sdf()
    dense = extract_mesh_dense(sdf, CUBE_MIN, CUBE_MAX, 65)
    refined = extract_mesh(sdf, CUBE_MIN, CUBE_MAX, 65, coarse_resolution=17, lipschitz=1.25 * lipschitz_bound)
    # The perturbation moves the surface by a few cells, not a negligible amount.
    assert np.abs(np.linalg.norm(dense.vertices, axis=1) - 0.55).max() > 2.0 / 64
    assert_same_mesh(refined, dense)
    assert refined.evaluations < dense.evaluations / 2


def test_evaluations_count_calls_and_points_are_unique():
    seen = []

    def counting_sdf(points):
        assert points.shape[0] <= 5000 and points.dtype == np.float32
        seen.append(points.copy())
        return spheres_union_sdf(points)

    refined = extract_mesh(counting_sdf, CUBE_MIN, CUBE_MAX, 65, coarse_resolution=9, batch_points=5000)
    points = np.concatenate(seen)
    assert refined.evaluations == len(points)
    assert len(np.unique(points, axis=0)) == len(points)
    assert_same_mesh(refined, extract_mesh_dense(spheres_union_sdf, CUBE_MIN, CUBE_MAX, 65, batch_points=7777))

    seen.clear()
    dense = extract_mesh_dense(counting_sdf, CUBE_MIN, CUBE_MAX, 33, batch_points=5000)
    assert dense.evaluations == sum(len(batch) for batch in seen) == 33**3


@pytest.mark.parametrize("extract", [extract_mesh_dense, extract_mesh])
def test_empty_level_set_gives_empty_mesh(extract):
    mesh = extract(lambda p: np.ones(len(p), dtype=np.float32), CUBE_MIN, CUBE_MAX, 33)
    assert mesh.vertices.shape == (0, 3) and mesh.faces.shape == (0, 3)
    assert mesh.faces.dtype == np.int64 and mesh.evaluations > 0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(resolution=1), "resolution must be an integer of at least 2"),
        (dict(resolution=64.0), "resolution must be an integer"),
        (dict(bounds_max=(1.0, -1.0, 1.0)), "bounds_min must be below bounds_max"),
        (dict(bounds_max=(1.0, 1.0)), "must have shape"),
        (dict(bounds_min=(np.nan, -1.0, -1.0)), "bounds must be finite"),
        (dict(batch_points=0), "batch_points must be a positive integer"),
        (dict(sdf=lambda p: np.zeros((len(p), 1), dtype=np.float32)), r"sdf returned shape \(\d+, 1\)"),
        (dict(sdf=lambda p: np.full(len(p), np.nan, dtype=np.float32)), "non-finite"),
    ],
)
@pytest.mark.parametrize("extract", [extract_mesh_dense, extract_mesh])
def test_bad_arguments_raise(extract, kwargs, message):
    arguments = dict(sdf=sphere_sdf, bounds_min=CUBE_MIN, bounds_max=CUBE_MAX, resolution=33) | kwargs
    with pytest.raises(ValueError, match=message):
        extract(**arguments)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(resolution=64), r"nearest valid resolutions are 33 and 65"),
        (dict(resolution=17), r"resolution \(17\) must be at least coarse_resolution \(33\)"),
        (dict(coarse_resolution=1), "coarse_resolution must be an integer of at least 2"),
        (dict(lipschitz=0.0), "lipschitz must be a finite positive number"),
    ],
)
def test_coarse_to_fine_bad_arguments_raise(kwargs, message):
    arguments = dict(sdf=sphere_sdf, bounds_min=CUBE_MIN, bounds_max=CUBE_MAX, resolution=65) | kwargs
    with pytest.raises(ValueError, match=message):
        extract_mesh(**arguments)
