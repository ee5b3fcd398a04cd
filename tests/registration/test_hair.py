"""Hair / non-skin segmentation on a render of a simulated head with hair."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from nphm_core.frontend.landmarks.detectors import detect_landmarks
from nphm_core.registration.hair import hair_mask_2d, vertices_under_mask
from nphm_core.scans.render import RenderParams, frontal_camera, render_scan
from nphm_core.sources.config import ScannerParams
from nphm_core.sources.expressions import expression_parameters
from nphm_core.sources.scanner import SubjectStyle, simulate_scan


@pytest.fixture(scope="module")
def scanned_head(synthetic_head):
    model = synthetic_head
    rng = np.random.default_rng(3)
    style = SubjectStyle(np.ones(3), np.array([40.0, 28.0, 20.0]), 0.055, 7)  # dark hair
    expression, pose = expression_parameters(model, "neutral_open")
    scan, truth = simulate_scan(model, model.vertex_colors, np.zeros(model.num_shape), expression, pose, style, ScannerParams(vertices=40000, yaw_deg=5, pitch_deg=3), rng)
    camera = frontal_camera(scan.vertices, RenderParams())
    image = render_scan(scan, camera, shading=0.5, key_light_deg=0.0)
    points = detect_landmarks(image.rgb, "mediapipe", 0.5, mirror=False).raw
    return scan, truth, camera, image, points


def test_hair_is_masked_and_the_face_is_not(scanned_head):
    scan, truth, camera, image, points = scanned_head
    mask = hair_mask_2d(image.rgb, image.depth, points, max_distance=4.0)
    under = vertices_under_mask(scan.vertices, camera, image.depth, mask, tolerance=2.0)
    # Truth per scan vertex: is its nearest true model vertex under hair?
    _, nearest = cKDTree(truth.vertex_positions).query(scan.vertices)
    true_hair = truth.hair_mask[nearest]
    visible_hair = true_hair & vertices_under_mask(scan.vertices, camera, image.depth, image.depth > 0, 2.0)
    assert under.sum() > 100
    assert (under & true_hair).sum() / under.sum() > 0.8  # what is masked is hair
    assert (under & visible_hair).sum() / visible_hair.sum() > 0.5  # most hair the camera sees is masked
    face_pixels = np.zeros_like(mask)
    face_pixels[int(points[10, 1]) : int(points[152, 1]), int(points[234, 0]) : int(points[454, 0])] = True
    assert mask[face_pixels].mean() < 0.05
