"""Retried views (turned images back to pixels of the original) and units estimated from a
scan's landmarks."""
from __future__ import annotations

import numpy as np
import pytest

from nphm_core.frontend.backproject import estimate_units
from nphm_core.frontend.landmarks.views import FACING, shows_colours, turned_camera, unturn_pixels
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT, MM_PER_UNIT
from nphm_core.pipeline.errors import ScanError
from nphm_core.scans.render import Camera, Render


@pytest.mark.parametrize("turns", [0, 1, 2, 3])
def test_pixels_found_on_a_turned_image_map_back_to_the_original(turns):
    """A marked pixel of a non-square image, found on np.rot90(image, turns), maps back."""
    rng = np.random.default_rng(turns)
    height, width = 48, 64
    marked = np.column_stack([rng.integers(0, width, 20), rng.integers(0, height, 20)])
    image = np.zeros((height, width), dtype=int)
    image[marked[:, 1], marked[:, 0]] = np.arange(1, 21)
    turned = np.rot90(image, turns)
    rows, cols = np.nonzero(turned)
    order = np.argsort(turned[rows, cols])
    found = np.column_stack([cols, rows])[order].astype(float)
    assert np.array_equal(unturn_pixels(found, turns, width, height), marked)


def test_every_facing_turns_its_axis_to_the_camera_and_a_turned_camera_sees_the_same_pixels():
    for facing, rotation in FACING.items():
        axis = np.zeros(3)
        axis["xyz".index(facing[1])] = 1.0 if facing[0] == "+" else -1.0
        assert np.allclose(rotation @ axis, [0.0, 0.0, 1.0]) and np.isclose(np.linalg.det(rotation), 1.0)
        camera = Camera(np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]]), np.diag([1.0, -1, -1]), np.array([0, 0, 500.0]), 64, 48)
        points = np.random.default_rng(0).normal(0, 20, (10, 3))
        seen, _ = camera.project(points @ rotation.T)
        assert np.allclose(turned_camera(camera, rotation).project(points)[0], seen)


def _template_landmarks() -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.normal(0.0, 0.15, (68, 3))  # NPHM units: a face ~ 40 mm across


@pytest.mark.parametrize("unit", ["um", "mm", "cm", "m"])
def test_units_are_estimated_from_the_landmarks_size_and_any_pose(unit):
    canonical = _template_landmarks()
    rotation = np.linalg.qr(np.random.default_rng(2).normal(size=(3, 3)))[0]
    lifted = canonical * MM_PER_CANONICAL_UNIT * 1.2 / MM_PER_UNIT[unit] @ rotation.T + 7.0  # a head 20 % larger
    lifted[[20, 30, 40]] = np.nan  # dropped landmarks
    name, estimate = estimate_units(lifted, canonical, "scan.ply")
    assert name == unit and estimate == pytest.approx(MM_PER_UNIT[unit] / 1.2)


def test_a_size_between_units_is_an_error_naming_the_file():
    canonical = _template_landmarks()
    with pytest.raises(ScanError, match=r"scan\.ply: the face measures 3\.2 mm per scan unit.*set data\.scan_units"):
        estimate_units(canonical * MM_PER_CANONICAL_UNIT / 3.2, canonical, "scan.ply")
    with pytest.raises(ScanError, match="too few to estimate"):
        estimate_units(np.full((68, 3), np.nan), canonical, "scan.ply")


def test_a_render_shows_colours_only_where_the_scan_has_them():
    depth = np.zeros((8, 8), np.float32)
    depth[2:6, 2:6] = 1.0
    grey = np.full((8, 8, 3), 90, np.uint8)
    grey[0, 0] = [255, 0, 0]  # a background pixel (no depth) does not count
    assert not shows_colours(Render(grey, depth))
    tinted = grey.copy()
    tinted[3, 3] = [120, 90, 80]
    assert shows_colours(Render(tinted, depth))
    assert not shows_colours(Render(grey, np.zeros_like(depth)))
