"""The detector's offsets from the template's landmarks: measured on the template's heads,
carried into a scan's frame, and taken off a scan of another head."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import random_rotation

from nphm_core.frontend.config import LandmarksParams
from nphm_core.frontend.landmarks.calibration import LandmarkCalibration, apply_calibration, calibrate_landmarks
from nphm_core.frontend.scan_landmarks import scan_landmarks
from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.geometry.similarity import Similarity
from nphm_core.geometry.units import NPHM_UNITS_PER_METRE
from nphm_core.scans.morphable import LANDMARKS_USED
from nphm_core.scans.render import RenderParams
from nphm_core.scans.scan_io import Scan
from nphm_core.sources.config import ScannerParams
from nphm_core.sources.expressions import expression_parameters
from nphm_core.sources.scanner import SubjectStyle, simulate_scan


def _plane_scan(similarity: Similarity):
    """The closest points of the canonical z = 0 plane (a 4 x 4 NPHM-unit square) moved by
    ``similarity``, as :func:`apply_calibration` asks for them."""
    plane = trimesh.creation.box(extents=(4.0, 4.0, 1e-6))
    raycaster = MeshRaycaster(similarity.apply(np.asarray(plane.vertices)), np.asarray(plane.faces))
    return lambda points, bounds: closest_points(raycaster, points)[0]


def test_offsets_are_carried_into_the_scans_frame_and_onto_its_surface(rng):
    canonical = np.column_stack([rng.uniform(-0.3, 0.3, (68, 2)), np.zeros(68)])
    to_scan = Similarity(250.0 * 1.07, random_rotation(rng), np.array([10.0, -40.0, 300.0]))  # NPHM units -> mm
    lifted = to_scan.apply(canonical)
    lifted[LANDMARKS_USED[:3]] = np.nan
    offsets = np.column_stack([rng.normal(0.0, 0.01, (68, 2)), rng.normal(0.0, 0.005, 68)])
    corrected = apply_calibration(lifted, canonical, offsets, _plane_scan(to_scan))
    # The offset's in-plane part moves the landmark; its part off the surface is undone by
    # putting the landmark back on the scan.
    expected = to_scan.apply(canonical + offsets * [1.0, 1.0, 0.0])
    seen = np.isfinite(lifted).all(axis=1)
    assert np.isnan(corrected[~seen]).all()
    np.testing.assert_allclose(corrected[seen], expected[seen], atol=1e-3)
    assert apply_calibration(lifted, canonical, None, _plane_scan(to_scan)) is lifted


def test_too_few_landmarks_are_left_as_they_are(rng):
    canonical = rng.normal(0.0, 0.2, (68, 3))
    lifted = np.full((68, 3), np.nan)
    lifted[LANDMARKS_USED[:5]] = 250.0 * canonical[LANDMARKS_USED[:5]]
    same = apply_calibration(lifted, canonical, np.ones((68, 3)), _plane_scan(Similarity(1.0, np.eye(3), np.zeros(3))))
    assert same is lifted


def test_the_calibration_reads_back_and_none_corrects_nothing(rng):
    calibration = LandmarkCalibration(None, rng.normal(size=(68, 3)), {"colour": 0, "grey": 3})
    again = LandmarkCalibration.from_json(calibration.to_json())
    assert again.colour is None and again.heads == {"colour": 0, "grey": 3}
    np.testing.assert_array_equal(again.grey, calibration.grey)
    assert LandmarkCalibration.none().offsets(True) is None and LandmarkCalibration.none().offsets(False) is None


@pytest.fixture(scope="module")
def template(synthetic_head):
    return synthetic_head


def test_zero_heads_measure_nothing(template):
    assert calibrate_landmarks(template, RenderParams(), LandmarksParams(calibration_heads=0), seed=0).offsets(False) is None


def test_the_calibration_brings_a_colourless_scan_of_another_head_nearer_its_landmarks(template):
    """Measured on four heads of the template, taken off a scan of a fifth, drawn apart,
    turned and scanned with noise and without colours: the detector's grey brows sit
    several mm from the template's, the same on every head."""
    calibration = calibrate_landmarks(template, RenderParams(), LandmarksParams(calibration_heads=4), seed=0)
    assert calibration.heads == {"colour": 4, "grey": 4}
    assert np.isfinite(calibration.colour).all() and np.isfinite(calibration.grey).all()
    rng = np.random.default_rng(11)
    expression, pose = expression_parameters(template, "neutral_open")
    scanner = ScannerParams(vertices=30000, yaw_deg=15.0, pitch_deg=8.0, roll_deg=3.0, hair=False, holes=0)
    scan, truth = simulate_scan(
        template, template.vertex_colors, rng.normal(size=template.num_shape), expression, pose, SubjectStyle.random(rng), scanner, rng
    )
    grey = Scan(vertices=scan.vertices, faces=scan.faces)
    canonical = NPHM_UNITS_PER_METRE * template.landmarks(template.v_template)
    found = scan_landmarks(grey, "mm", canonical, "grey head", calibration=calibration)
    assert not found.view.colours
    errors = {
        name: np.nanmedian(np.linalg.norm(points - truth.landmarks, axis=1)[LANDMARKS_USED])
        for name, points in (("detected", found.points), ("calibrated", found.template_points))
    }
    assert errors["calibrated"] < 0.85 * errors["detected"], errors
    uncalibrated = scan_landmarks(grey, "mm", canonical, "grey head")
    np.testing.assert_array_equal(uncalibrated.template_points, uncalibrated.points)
    np.testing.assert_array_equal(uncalibrated.points, found.points)
