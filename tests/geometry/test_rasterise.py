"""The rasterised frame and the culled ray casters give the whole-mesh ray cast's answers."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import random_rotation

from nphm_core.geometry import rasterise
from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.scans.render import RenderParams, frame_hits, frontal_camera, screen_faces


@pytest.fixture
def two_spheres():
    """A sphere half hidden behind another, with some faces flipped: occlusion, both
    windings and silhouettes in one frame (mm)."""
    front = trimesh.creation.icosphere(subdivisions=4, radius=60.0)
    back = trimesh.creation.icosphere(subdivisions=3, radius=80.0)
    back.apply_translation([50.0, 20.0, -150.0])
    mesh = trimesh.util.concatenate([front, back])
    faces = np.asarray(mesh.faces).copy()
    faces[::3] = faces[::3, ::-1]
    return np.asarray(mesh.vertices, dtype=np.float64), faces


@pytest.mark.parametrize("chunk", [rasterise.CHUNK_FACES, 997])
def test_rasterised_frame_matches_the_ray_cast(two_spheres, rng, chunk, monkeypatch):
    monkeypatch.setattr(rasterise, "CHUNK_FACES", chunk)  # one pass, or passes merged per pixel
    vertices, faces = two_spheres
    vertices = vertices @ random_rotation(rng).T
    camera = frontal_camera(vertices, RenderParams(width=160, height=120))
    cast, _ = frame_hits(vertices, faces, camera, MeshRaycaster(vertices, faces))
    drawn, _ = frame_hits(vertices, faces, camera)
    np.testing.assert_array_equal(drawn.hit, cast.hit)
    assert drawn.hit.mean() > 0.2
    same = drawn.hit & (drawn.face == cast.face)
    assert same.sum() >= 0.999 * drawn.hit.sum()  # pixel centres on a shared edge may differ
    np.testing.assert_allclose(drawn.t[drawn.hit], cast.t[drawn.hit], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(drawn.bary[same], cast.bary[same], atol=1e-4)
    np.testing.assert_allclose(drawn.normal[same], cast.normal[same], atol=1e-4)


def test_a_triangle_behind_the_camera_is_not_drawn():
    vertices = np.array([[-1.0, -1.0, 5.0], [1.0, -1.0, 5.0], [0.0, 1.0, 5.0]])
    camera = frontal_camera(vertices, RenderParams(width=64, height=64))
    behind = vertices.copy()
    behind[:, 2] = camera.centre[2] + 1.0
    hits, _ = frame_hits(np.vstack([vertices, behind]), np.array([[0, 1, 2], [3, 4, 5]]), camera)
    assert hits.hit.any() and set(np.unique(hits.face[hits.hit])) == {0}


def test_culled_caster_answers_rays_through_its_pixels_as_the_whole_mesh(two_spheres, rng, monkeypatch):
    monkeypatch.setattr(rasterise, "CHUNK_FACES", 997)
    vertices, faces = two_spheres
    camera = frontal_camera(vertices, RenderParams(width=200, height=200))
    surface = screen_faces(vertices, faces, camera)
    pixels = rng.uniform(0, 200, size=(68, 2))
    pixels[:3] = np.nan
    culled = surface.raycaster_through(pixels)
    assert len(surface.faces_over(np.array([[90, 90, 110, 110]]))) < len(faces) / 10
    rays = camera.pixel_rays(pixels[3:])
    whole = MeshRaycaster(vertices, faces).cast(camera.centre[None], rays)
    part = culled.cast(camera.centre[None], rays)
    np.testing.assert_array_equal(part.face, whole.face)
    np.testing.assert_array_equal(part.t, whole.t)


def test_culled_caster_gives_the_closest_points_of_the_whole_mesh(two_spheres, rng):
    vertices, faces = two_spheres
    camera = frontal_camera(vertices, RenderParams(width=200, height=200))
    surface = screen_faces(vertices, faces, camera)
    on_surface = vertices[rng.choice(len(vertices), 40, replace=False)]
    radii = rng.uniform(0.5, 8.0, size=40)
    points = on_surface + rng.normal(size=(40, 3)) * radii[:, None] / np.sqrt(3) / 2
    bound = np.linalg.norm(points - on_surface, axis=1)
    whole = closest_points(MeshRaycaster(vertices, faces), points)
    part = closest_points(surface.raycaster_near(points, bound), points)
    np.testing.assert_allclose(part[1], whole[1], atol=1e-5)
    np.testing.assert_allclose(part[0], whole[0], atol=1e-4)  # ids may differ where faces share the point


def test_closest_points_grow_their_ball_until_exact_however_loose_the_bound(two_spheres, rng, monkeypatch):
    monkeypatch.setattr(rasterise, "CHUNK_FACES", 997)
    vertices, faces = two_spheres
    camera = frontal_camera(vertices, RenderParams(width=200, height=200))
    surface = screen_faces(vertices, faces, camera)
    on_surface = vertices[rng.choice(len(vertices), 30, replace=False)]
    points = on_surface + rng.normal(size=(30, 3)) * rng.uniform(0.1, 15.0, size=(30, 1))
    points[0] = np.nan
    loose = np.linalg.norm(points - on_surface, axis=1) * 3.0 + 40.0  # true but far from tight
    whole = closest_points(MeshRaycaster(vertices, faces), points[1:])[0]
    found = surface.closest_points(points, loose)
    assert np.isnan(found[0]).all()
    np.testing.assert_allclose(found[1:], whole, atol=1e-4)
