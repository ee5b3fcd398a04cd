"""Detections averaged with their mirror image's."""
from __future__ import annotations

import numpy as np
import pytest

from nphm_core.frontend.landmarks import detectors
from nphm_core.frontend.landmarks.detectors import IBUG68_MIRROR, Detection, detect_landmarks
from nphm_core.pipeline.errors import ScanError

WIDTH = 200


def test_the_mirror_table_swaps_left_and_right_of_a_symmetric_face(synthetic_head):
    mirror = np.array(IBUG68_MIRROR)
    assert sorted(mirror.tolist()) == list(range(68))
    np.testing.assert_array_equal(mirror[mirror], np.arange(68))
    model = synthetic_head
    landmarks = model.landmarks(model.v_template)
    flipped = landmarks[mirror] * [-1.0, 1.0, 1.0]
    face = np.linalg.norm(landmarks[36] - landmarks[45])
    assert np.median(np.linalg.norm(flipped - landmarks, axis=1)) < 0.05 * face


def _fake(own: np.ndarray, on_mirror: np.ndarray | None):
    """A detector giving ``own`` on the image (its left column bright) and ``on_mirror`` on
    the mirrored one (no face there when None)."""

    def detect(rgb: np.ndarray, min_confidence: float) -> Detection:
        if rgb[0, 0, 0] == 255:
            return Detection(own, own, "fake", 0.9)
        if on_mirror is None:
            raise ScanError("no face found by fake")
        return Detection(on_mirror, on_mirror, "fake", 0.8)

    return detect


@pytest.fixture
def image():
    rgb = np.zeros((WIDTH, WIDTH, 3), np.uint8)
    rgb[:, 0] = 255
    return rgb


def test_each_landmark_is_the_mean_of_its_own_and_its_partners_flipped_back(rng, image, monkeypatch):
    own = rng.uniform(40.0, 160.0, (68, 2))
    truth = own + rng.normal(0.0, 1.0, (68, 2))
    # What the detector sees on the mirrored image: the truth flipped, partners swapped.
    on_mirror = (truth * [-1.0, 1.0] + [WIDTH - 1, 0.0])[list(IBUG68_MIRROR)]
    monkeypatch.setitem(detectors.DETECTORS, "fake", _fake(own, on_mirror))
    found = detect_landmarks(image, "fake", 0.5, mirror=True)
    np.testing.assert_allclose(found.ibug68, 0.5 * (own + truth))
    assert found.confidence == 0.9 and found.raw is own
    assert detect_landmarks(image, "fake", 0.5, mirror=False).ibug68 is own


def test_a_mirror_without_the_face_or_with_another_one_is_ignored(rng, image, monkeypatch):
    own = rng.uniform(40.0, 160.0, (68, 2))
    monkeypatch.setitem(detectors.DETECTORS, "fake", _fake(own, None))
    assert detect_landmarks(image, "fake", 0.5, mirror=True).ibug68 is own
    elsewhere = (own + [60.0, 0.0]) * [-1.0, 1.0] + [WIDTH - 1, 0.0]
    monkeypatch.setitem(detectors.DETECTORS, "fake", _fake(own, elsewhere[list(IBUG68_MIRROR)]))
    assert detect_landmarks(image, "fake", 0.5, mirror=True).ibug68 is own
