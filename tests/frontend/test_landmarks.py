"""The detectors run for real on a render of a simulated ICT head."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import ICT_NPZ, requires_ict

from nphm_core.frontend.landmarks.detectors import detect_landmarks
from nphm_core.frontend.landmarks.ibug import MEDIAPIPE_TO_IBUG68, mediapipe_to_ibug68
from nphm_core.pipeline.errors import ScanError
from nphm_core.scans.morphable import LANDMARKS_USED
from nphm_core.scans.render import RenderParams, frontal_camera, render_scan
from nphm_core.sources.albedo import paint_albedo
from nphm_core.sources.config import ScannerParams
from nphm_core.sources.expressions import expression_parameters
from nphm_core.sources.scanner import SubjectStyle, simulate_scan


def test_mapping_averages_pairs():
    points = np.arange(478 * 2, dtype=float).reshape(478, 2)
    mapped = mediapipe_to_ibug68(points)
    assert mapped.shape == (68, 2) and len(MEDIAPIPE_TO_IBUG68) == 68
    np.testing.assert_allclose(mapped[3], (points[132] + points[58]) / 2)
    np.testing.assert_allclose(mapped[30], (points[4] + points[5]) / 2)
    np.testing.assert_allclose(mapped[36], points[33])


@pytest.fixture(scope="module")
def ict_render():
    from nphm_core.sources.ict import load_ict_model

    model = load_ict_model(ICT_NPZ)
    albedo = paint_albedo(model.v_template, model.landmarks(model.v_template), model.vertex_regions)
    rng = np.random.default_rng(7)
    expression, pose = expression_parameters(model, "neutral_open")
    scan, truth = simulate_scan(
        model, albedo, rng.normal(size=model.num_shape), expression, pose, SubjectStyle.random(rng), ScannerParams(vertices=30000), rng
    )
    camera = frontal_camera(scan.vertices, RenderParams())
    image = render_scan(scan, camera, shading=0.5, key_light_deg=0.0)
    return image.rgb, camera.project(truth.landmarks)[0]


@requires_ict()
@pytest.mark.parametrize("detector, tolerance_px", [("mediapipe", 8.0), ("dlib", 8.0)])
def test_detector_finds_the_face_where_the_truth_is(ict_render, detector, tolerance_px):
    rgb, true_pixels = ict_render
    detection = detect_landmarks(rgb, detector, 0.5, mirror=False)
    assert detection.ibug68.shape == (68, 2)
    error = np.linalg.norm(detection.ibug68[LANDMARKS_USED] - true_pixels[LANDMARKS_USED], axis=1)
    assert np.median(error) < tolerance_px


@pytest.mark.parametrize("detector", ["mediapipe", "dlib"])
def test_no_face_in_a_blank_image(detector):
    with pytest.raises(ScanError, match="no face found"):
        detect_landmarks(np.full((480, 480, 3), 96, np.uint8), detector, 0.5, mirror=False)


def test_unknown_detector_is_a_clear_error():
    with pytest.raises(ScanError, match="unknown landmark detector 'facepp'"):
        detect_landmarks(np.zeros((8, 8, 3), np.uint8), "facepp", 0.5, mirror=False)


def test_mediapipe_finds_the_synthetic_head_in_an_uncoloured_shaded_render(synthetic_head):
    """The procedural head reads as a head by its shape alone, not only by its paint."""
    model = synthetic_head
    rng = np.random.default_rng(2)
    expression, pose = expression_parameters(model, "neutral_open")
    scan, _ = simulate_scan(
        model, model.vertex_colors, rng.normal(size=model.num_shape), expression, pose, SubjectStyle.random(rng),
        ScannerParams(vertices=30000), rng,
    )
    scan.vertex_colors = None
    image = render_scan(scan, frontal_camera(scan.vertices, RenderParams()), shading=1.0, key_light_deg=0.0)
    assert detect_landmarks(image.rgb, "mediapipe", 0.5, mirror=False).ibug68.shape == (68, 2)
