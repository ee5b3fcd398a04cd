import numpy as np
import pytest
import trimesh
from PIL import Image

from nphm_core.frontend.backproject import GRAZING, MISSED, OK, SILHOUETTE, backproject, check_units
from nphm_core.frontend.config import BackprojectParams
from nphm_core.geometry.raycast import MeshRaycaster
from nphm_core.pipeline.errors import ScanError
from nphm_core.scans.render import Camera, RenderParams, frontal_camera, render_scan
from nphm_core.scans.scan_io import Scan, load_scan, save_scan


def _scan(mesh: trimesh.Trimesh, colours=None) -> Scan:
    return Scan(vertices=np.asarray(mesh.vertices, float), faces=np.asarray(mesh.faces, np.int64), vertex_colors=colours)


@pytest.fixture
def fine_sphere():
    return trimesh.creation.icosphere(subdivisions=6, radius=100.0)  # mm


def test_camera_projects_its_own_rays(rng):
    camera = frontal_camera(rng.normal(size=(100, 3)) * 50, RenderParams(width=320, height=240))
    pixels = rng.uniform([0, 0], [320, 240], size=(50, 2))
    depth = rng.uniform(100, 900, size=50)
    points = camera.centre + camera.pixel_rays(pixels) * depth[:, None]
    projected, projected_depth = camera.project(points)
    np.testing.assert_allclose(projected, pixels, atol=1e-8)
    np.testing.assert_allclose(projected_depth, depth, rtol=1e-10)
    assert Camera.from_json(camera.to_json()).to_json() == camera.to_json()


def test_frontal_render_of_a_sphere(fine_sphere):
    scan = _scan(fine_sphere)
    camera = frontal_camera(scan.vertices, RenderParams(width=200, height=200))
    image = render_scan(scan, camera, shading=1.0, key_light_deg=0.0)
    assert image.rgb.shape == (200, 200, 3) and image.rgb.dtype == np.uint8
    centre_depth = image.depth[100, 100]
    # The pixel centre (99.5 offset) is ~on the optical axis: depth = distance - radius.
    assert centre_depth == pytest.approx(camera.centre[2] - 100.0, abs=0.3)
    assert image.depth[0, 0] == 0 and tuple(image.rgb[0, 0]) == (96, 96, 96)
    # Lambert shading: the centre faces the light, the rim does not.
    row = image.rgb[100, :, 0].astype(int)
    inside = np.flatnonzero(image.depth[100] > 0)
    assert row[100] > row[inside[0] + 1] + 30


def test_a_key_light_above_the_camera_lights_a_colourless_sphere_from_the_top(fine_sphere):
    scan = _scan(fine_sphere)
    camera = frontal_camera(scan.vertices, RenderParams(width=200, height=200))
    headlight = render_scan(scan, camera, shading=1.0, key_light_deg=0.0).rgb[:, 100, 0].astype(int)
    keyed = render_scan(scan, camera, shading=1.0, key_light_deg=30.0).rgb[:, 100, 0].astype(int)
    seen = np.flatnonzero(render_scan(scan, camera, shading=1.0, key_light_deg=0.0).depth[:, 100] > 0)
    top, bottom = seen[0] + 10, seen[-1] - 10
    assert abs(headlight[top] - headlight[bottom]) <= 2  # symmetric about the optical axis
    assert keyed[top] > keyed[bottom] + 30  # image row 0 is up: the light is above
    # The brightest row moves up from the centre, towards the light.
    assert np.argmax(keyed[seen]) + seen[0] < 100 - 10
    coloured = _scan(fine_sphere, np.full((len(fine_sphere.vertices), 3), 200, np.uint8))
    same = [render_scan(coloured, camera, shading=1.0, key_light_deg=k).rgb for k in (0.0, 30.0)]
    np.testing.assert_array_equal(same[0], same[1])  # coloured scans keep the light at the camera


def test_vertex_colours_reach_the_image(fine_sphere):
    colours = np.tile([[255, 0, 0]], (len(fine_sphere.vertices), 1)).astype(np.uint8)
    colours[fine_sphere.vertices[:, 0] > 0] = [0, 0, 255]
    scan = _scan(fine_sphere, colours)
    camera = frontal_camera(scan.vertices, RenderParams(width=100, height=100))
    rgb = render_scan(scan, camera, shading=0.0, key_light_deg=0.0).rgb
    assert tuple(rgb[50, 30]) == (255, 0, 0)  # image left = subject's right = -x
    assert tuple(rgb[50, 70]) == (0, 0, 255)


def test_backprojected_points_lie_on_the_surface(fine_sphere, rng):
    scan = _scan(fine_sphere)
    camera = frontal_camera(scan.vertices, RenderParams(width=400, height=400))
    image = render_scan(scan, camera, shading=0.5, key_light_deg=0.0)
    raycaster = MeshRaycaster(scan.vertices, scan.faces)
    pixels = rng.uniform(150, 250, size=(68, 2))
    lifted = backproject(raycaster, camera, image.depth, pixels, BackprojectParams(), mm_per_unit=1.0)
    assert lifted.valid.all()
    closest, distance, _ = trimesh.proximity.closest_point(fine_sphere, lifted.points)
    assert distance.max() < 1e-3
    projected, _ = camera.project(lifted.points)
    np.testing.assert_allclose(projected, pixels, atol=1e-3)


def test_silhouette_misses_and_grazing_are_dropped(fine_sphere):
    scan = _scan(fine_sphere)
    camera = frontal_camera(scan.vertices, RenderParams(width=400, height=400))
    image = render_scan(scan, camera, shading=0.5, key_light_deg=0.0)
    raycaster = MeshRaycaster(scan.vertices, scan.faces)
    row = image.depth[200]
    rim = np.flatnonzero(row > 0)[0]
    pixels = np.full((68, 2), 200.0)
    pixels[0] = [2.0, 2.0]  # background
    pixels[1] = [rim, 200.0]  # on the silhouette
    pixels[2] = [rim + 3.0, 200.0]  # next to it, very oblique
    pixels[3] = [np.nan, np.nan]  # not detected
    lifted = backproject(raycaster, camera, image.depth, pixels, BackprojectParams(edge_window_px=2, max_incidence_deg=75.0), 1.0)
    assert lifted.status[0] == MISSED
    assert lifted.status[1] in (SILHOUETTE, GRAZING)
    assert lifted.status[2] in (SILHOUETTE, GRAZING)
    assert lifted.status[3] == "not_detected"
    assert (lifted.status[4:] == OK).all()
    assert np.isnan(lifted.points[:4]).all() and np.isfinite(lifted.points[4:]).all()
    assert sum(lifted.counts().values()) == 68


def test_units_check_catches_metres_declared_as_mm():
    with pytest.raises(ScanError, match="scan.ply: .* looks like it is in m, not mm"):
        check_units(4.0, "mm", "scan.ply")
    with pytest.raises(ScanError, match="looks like it is in mm, not cm"):
        check_units(0.0041, "cm", "scan.ply")
    check_units(0.0038, "mm", "scan.ply")
    check_units(4.3, "m", "scan.ply")


def test_a_textured_scan_renders_with_its_texture(tmp_path, fine_sphere):
    """OBJ + MTL + PNG, through the folder source's load/save and the render."""
    texture = np.zeros((64, 64, 3), np.uint8)
    texture[:, :32] = [250, 20, 20]
    texture[:, 32:] = [20, 20, 250]
    uv = np.column_stack([(fine_sphere.vertices[:, 0] > 0) * 0.5 + 0.25, np.full(len(fine_sphere.vertices), 0.5)])
    textured = trimesh.Trimesh(
        fine_sphere.vertices, fine_sphere.faces, process=False,
        visual=trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture)),
    )
    textured.export(tmp_path / "scan.obj")
    scan = load_scan(tmp_path / "scan.obj")
    assert scan.texture is not None and scan.uv is not None
    camera = frontal_camera(scan.vertices, RenderParams(width=100, height=100))
    direct = render_scan(scan, camera, shading=0.0, key_light_deg=0.0).rgb
    save_scan(tmp_path / "baked.ply", scan)
    baked = render_scan(load_scan(tmp_path / "baked.ply"), camera, shading=0.0, key_light_deg=0.0).rgb
    for image in (direct, baked):
        assert image[50, 25, 0] > 200 and image[50, 25, 2] < 60
        assert image[50, 75, 2] > 200 and image[50, 75, 0] < 60
