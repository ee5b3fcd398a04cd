"""The outer surface of a mesh: interior shells are found, what a scanner sees is kept."""
from __future__ import annotations

import numpy as np
import trimesh

from nphm_core.geometry.angles import angle_between_deg
from nphm_core.geometry.exterior import exterior_vertices, sphere_directions
from nphm_core.geometry.normals import vertex_normals
from nphm_core.scans.scan_io import Scan, submesh


def _nested_spheres() -> tuple[np.ndarray, np.ndarray, int]:
    """A sphere of radius 100 (the head) around one of radius 30 off its centre (teeth)."""
    outer = trimesh.creation.icosphere(subdivisions=3, radius=100.0)
    inner = trimesh.creation.icosphere(subdivisions=2, radius=30.0)
    vertices = np.concatenate([outer.vertices, inner.vertices + [20.0, 0.0, 10.0]])
    faces = np.concatenate([outer.faces, inner.faces + len(outer.vertices)])
    return vertices, faces, len(outer.vertices)


def _open_box_with_block() -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """A box without its top, a small block standing on its floor (an open mouth's teeth)."""
    box = trimesh.creation.box(extents=(100.0, 100.0, 100.0))
    top = box.triangles_center[:, 2] > 49.0
    box = trimesh.Trimesh(box.vertices, box.faces[~top], process=False)
    box = box.subdivide().subdivide()
    block = trimesh.creation.box(extents=(20.0, 20.0, 20.0))
    block.apply_translation([0.0, 0.0, -39.0])
    return box, block


def test_sphere_directions_are_unit_and_spread_over_the_sphere():
    directions = sphere_directions(128)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-12)
    assert np.linalg.norm(directions.mean(axis=0)) < 0.01
    # Every point of the sphere has a direction within ~15 deg.
    probes = trimesh.creation.icosphere(subdivisions=3).vertices
    nearest = directions[np.argmax(probes @ directions.T, axis=1)]
    assert angle_between_deg(probes, nearest).max() < 15.0


def test_a_shell_inside_a_closed_head_is_interior_and_the_head_exterior():
    vertices, faces, outer_count = _nested_spheres()
    for normals in (None, vertex_normals(vertices, faces)):
        exterior = exterior_vertices(vertices, faces, normals)
        assert exterior[:outer_count].all()
        assert not exterior[outer_count:].any()


def test_what_an_opening_shows_stays_and_units_do_not_matter():
    box, block = _open_box_with_block()
    vertices = np.concatenate([box.vertices, block.vertices])
    faces = np.concatenate([box.faces, block.faces + len(box.vertices)])
    for scale in (1e-3, 1.0, 1e3):
        exterior = exterior_vertices(vertices * scale, faces, vertex_normals(vertices, faces))
        assert exterior[: len(box.vertices)].all()  # inside and outside of the walls both see out
        block_top = block.vertices[:, 2] > -30.0
        assert exterior[len(box.vertices):][block_top].all()  # seen through the opening


def test_vertices_on_no_face_are_exterior_and_an_empty_mesh_is_fine():
    vertices, faces, outer_count = _nested_spheres()
    loose = np.concatenate([vertices, [[20.0, 0.0, 10.0]]])  # a stray point inside
    assert exterior_vertices(loose, faces)[-1]
    assert exterior_vertices(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)).shape == (0,)


def test_submesh_keeps_the_faces_of_kept_vertices_with_their_colours_and_uv(rng):
    vertices, faces, outer_count = _nested_spheres()
    colours = rng.integers(0, 255, size=(len(vertices), 3), dtype=np.uint8)
    uv = rng.uniform(size=(len(vertices), 2))
    keep = np.zeros(len(vertices), dtype=bool)
    keep[outer_count:] = True
    keep[outer_count] = False  # its faces go, and with them no other vertex of the shell
    part = submesh(Scan(vertices, faces, vertex_colors=colours, uv=uv), keep)
    assert len(part.faces) == keep[faces].all(axis=1).sum() == len(faces) - (faces < outer_count).all(axis=1).sum() - 5
    assert len(part.vertices) == len(vertices) - outer_count - 1
    np.testing.assert_array_equal(part.vertices[part.faces], vertices[faces[keep[faces].all(axis=1)]])
    np.testing.assert_array_equal(part.vertex_colors, colours[outer_count + 1:])
    np.testing.assert_array_equal(part.uv, uv[outer_count + 1:])
