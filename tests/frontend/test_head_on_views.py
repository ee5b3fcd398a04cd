"""Faces found turned away are looked at head-on; retried views show a scan's colours."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import random_rotation
from scipy.spatial.transform import Rotation

from nphm_core.frontend.landmarks import views
from nphm_core.frontend.landmarks.detectors import Detection
from nphm_core.frontend.scan_landmarks import scan_landmarks
from nphm_core.geometry.angles import rotation_angle_deg
from nphm_core.pipeline.errors import ScanError
from nphm_core.scans.morphable import LANDMARKS_USED
from nphm_core.scans.render import RenderParams, frontal_camera, render_scan
from nphm_core.sources.config import ScannerParams
from nphm_core.sources.expressions import expression_parameters
from nphm_core.sources.scanner import SubjectStyle, simulate_scan


@pytest.fixture(scope="module")
def head(synthetic_head):
    """A synthetic head scan facing +z (mm, colours) and its true landmarks."""
    model = synthetic_head
    rng = np.random.default_rng(3)
    expression, pose = expression_parameters(model, "neutral_open")
    params = ScannerParams(vertices=30000, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, hair=False, holes=0)
    scan, truth = simulate_scan(model, model.vertex_colors, rng.normal(size=model.num_shape), expression, pose, SubjectStyle.random(rng), params, rng)
    return scan, truth.landmarks, model.landmarks(model.v_template)


def test_the_face_orientation_recovers_a_known_turn_despite_stray_landmarks(rng):
    canonical = rng.normal(0.0, 0.15, (68, 3))
    rotation = random_rotation(rng)
    lifted = 250.0 * canonical @ rotation.T + [10.0, -40.0, 300.0]
    lifted[LANDMARKS_USED[:4]] += [0.0, 0.0, 200.0]  # on the wall behind a hole's rim
    lifted[LANDMARKS_USED[4:6]] = np.nan
    found = views.face_orientation(lifted, canonical)
    assert rotation_angle_deg(found.T @ rotation) < 0.5
    assert views.face_orientation(np.full((68, 3), np.nan), canonical) is None


@pytest.mark.parametrize("yaw_deg", [65.0, -70.0])
def test_a_head_scanned_near_profile_is_found_on_a_head_on_view(head, yaw_deg):
    scan, truth, canonical = head
    turn = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    centre = scan.vertices.mean(axis=0)
    turned = type(scan)(vertices=(scan.vertices - centre) @ turn.T + centre, faces=scan.faces, vertex_colors=scan.vertex_colors)
    found = scan_landmarks(turned, "mm", canonical, "turned head")
    assert found.view.facing == "aimed" and found.view.retried and found.view.colours
    back = (found.points - centre) @ turn + centre
    error = np.linalg.norm(back[LANDMARKS_USED] - truth[LANDMARKS_USED], axis=1)
    assert np.nanmedian(error) < 4.0
    frontal = scan_landmarks(scan, "mm", canonical, "frontal head")
    assert frontal.view.facing == "+z" and not frontal.view.retried  # a frontal face keeps its view


def test_retried_views_show_the_scans_colours(head, monkeypatch):
    """A coloured scan in other axes whose grey renders the detector is unsure of."""
    scan, _, canonical = head
    turn = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # z up, the face towards -y
    turned = type(scan)(vertices=scan.vertices @ turn.T, faces=scan.faces, vertex_colors=scan.vertex_colors)
    real = views.detect_landmarks

    def sure_only_of_colours(rgb, detector, min_confidence, mirror=False):
        detection = real(rgb, detector, min_confidence, mirror)
        grey = np.ptp(rgb.reshape(-1, 3).astype(int), axis=1).max() <= 2
        return Detection(detection.ibug68, detection.raw, detection.detector, min(detection.confidence, 0.6) if grey else detection.confidence)

    monkeypatch.setattr(views, "detect_landmarks", sure_only_of_colours)
    first_camera = frontal_camera(turned.vertices, RenderParams())
    first = render_scan(turned, first_camera, 0.5, key_light_deg=0.0)
    found = views.find_face(lambda: turned, (first, first_camera), RenderParams(), "mediapipe", 0.5, 0.75, True, canonical, mirror=False)
    assert found.facing == "-y" and found.colours
    grey = type(scan)(vertices=turned.vertices, faces=turned.faces)
    with pytest.raises(ScanError, match="24 retried views .*grey; the best scored 0.60"):
        views.find_face(lambda: grey, (render_scan(grey, first_camera, 1.0, key_light_deg=0.0), first_camera), RenderParams(), "mediapipe", 0.5, 0.75, True, canonical, mirror=False)
