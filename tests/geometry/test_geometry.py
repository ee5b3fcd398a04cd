import numpy as np
import trimesh

from nphm_core.geometry.noise import fourier_noise
from nphm_core.geometry.normals import vertex_normals
from nphm_core.geometry.subdivide import midpoint_subdivide


def test_vertex_normals_match_a_naive_area_weighted_sum(sphere, rng):
    vertices = np.asarray(sphere.vertices) * rng.uniform(0.5, 2.0, 3)
    faces = np.asarray(sphere.faces)
    naive = np.zeros_like(vertices)
    for face in faces:
        a, b, c = vertices[face]
        naive[face] += np.cross(b - a, c - a)
    naive /= np.linalg.norm(naive, axis=1, keepdims=True)
    np.testing.assert_allclose(vertex_normals(vertices, faces), naive, atol=1e-12)


def test_sphere_normals_point_outwards(sphere):
    normals = vertex_normals(np.asarray(sphere.vertices), np.asarray(sphere.faces))
    assert np.einsum("ij,ij->i", normals, sphere.vertices).min() > 0.99


def test_midpoint_subdivision_keeps_vertices_and_area(sphere, rng):
    vertices = np.asarray(sphere.vertices)
    colours = rng.uniform(size=(len(vertices), 2))
    faces, attributes = midpoint_subdivide(np.asarray(sphere.faces), np.column_stack([vertices, colours]))
    assert len(faces) == 4 * len(sphere.faces)
    np.testing.assert_array_equal(attributes[: len(vertices)], np.column_stack([vertices, colours]))
    fine = trimesh.Trimesh(attributes[:, :3], faces, process=False)
    assert fine.area == np.float64(sphere.area) or abs(fine.area - sphere.area) < 1e-9 * sphere.area
    assert fine.is_watertight and fine.is_winding_consistent
    # Every new vertex is the midpoint of an edge of the coarse mesh, attributes too.
    edges = sphere.edges_unique
    midpoints = 0.5 * (np.column_stack([vertices, colours])[edges[:, 0]] + np.column_stack([vertices, colours])[edges[:, 1]])
    new = attributes[len(vertices):]
    order_new, order_mid = np.lexsort(new.T[::-1]), np.lexsort(midpoints.T[::-1])
    np.testing.assert_allclose(new[order_new], midpoints[order_mid], atol=1e-12)


def test_fourier_noise_is_smooth_and_normalised(rng):
    points = rng.uniform(-0.1, 0.1, size=(20000, 3))
    values = fourier_noise(points, (0.02, 0.01), np.random.default_rng(0))
    assert abs(values.mean()) < 0.1 and 0.6 < values.std() < 1.4
    nearby = fourier_noise(points + 1e-5, (0.02, 0.01), np.random.default_rng(0))
    assert np.abs(nearby - values).max() < 0.05
    np.testing.assert_array_equal(values, fourier_noise(points, (0.02, 0.01), np.random.default_rng(0)))
