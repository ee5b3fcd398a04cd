"""Face landmark detectors on an RGB image, returning iBUG-68 pixel positions.

``mediapipe``: MediaPipe's face mesh (478 points with refined irises) mapped to iBUG-68.
``dlib``: dlib's 68-point shape predictor (the model file ships in the
``face_recognition_models`` package), which gives iBUG-68 directly.
Detectors are built once per process and reused across scans.
"""
from __future__ import annotations

import dataclasses
import functools
import importlib.util
from pathlib import Path

import numpy as np

from nphm_core.frontend.landmarks.ibug import mediapipe_to_ibug68
from nphm_core.pipeline.errors import ScanError


@dataclasses.dataclass
class Detection:
    """ibug68: (68, 2) float64 pixel positions (x right, y down); raw: the detector's own
    points; confidence: how sure the detector is that a face is there (MediaPipe: its face
    detector's score in 0..1; dlib: its HOG score, mapped to about 0..1 by adding 0.5)."""

    ibug68: np.ndarray
    raw: np.ndarray
    detector: str
    confidence: float


@functools.lru_cache(maxsize=4)
def _mediapipe_face_mesh(min_confidence: float):
    import mediapipe as mp

    return mp.solutions.face_mesh.FaceMesh(
        static_image_mode=True, max_num_faces=1, refine_landmarks=True, min_detection_confidence=min_confidence
    )


@functools.lru_cache(maxsize=4)
def _mediapipe_face_detection(min_confidence: float):
    import mediapipe as mp

    return mp.solutions.face_detection.FaceDetection(model_selection=0, min_detection_confidence=min_confidence)


DLIB_PREDICTOR_FILE = "models/shape_predictor_68_face_landmarks.dat"


@functools.lru_cache(maxsize=1)
def _dlib_models():
    import dlib

    # Locate the model without importing face_recognition_models: its __init__ needs
    # pkg_resources, which current setuptools no longer ships.
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        raise ScanError("dlib detector needs the face_recognition_models package (pip install face_recognition_models)")
    predictor = Path(list(spec.submodule_search_locations)[0]) / DLIB_PREDICTOR_FILE
    return dlib.get_frontal_face_detector(), dlib.shape_predictor(str(predictor))


def detect_mediapipe(rgb: np.ndarray, min_confidence: float) -> Detection:
    image = np.ascontiguousarray(rgb)
    result = _mediapipe_face_mesh(min_confidence).process(image)
    if not result.multi_face_landmarks:
        raise ScanError("no face found by mediapipe")
    # The face mesh gives no score of its own; its face detector's score says how face-like
    # the view is (it drops on profiles, backs of heads and upside-down faces).
    faces = _mediapipe_face_detection(0.05).process(image).detections or []
    confidence = max((float(face.score[0]) for face in faces), default=0.0)
    height, width = rgb.shape[:2]
    points = np.array([[p.x * width - 0.5, p.y * height - 0.5] for p in result.multi_face_landmarks[0].landmark])
    return Detection(mediapipe_to_ibug68(points), points, "mediapipe", confidence)


def detect_dlib(rgb: np.ndarray, min_confidence: float) -> Detection:
    detector, predictor = _dlib_models()
    boxes, scores, _ = detector.run(np.ascontiguousarray(rgb), 1, -1.0)
    # dlib's HOG scores are not probabilities: map min_confidence onto its usual 0..1 range.
    candidates = [(score, box) for score, box in zip(scores, boxes) if score >= min_confidence - 0.5]
    if not candidates:
        raise ScanError("no face found by dlib")
    score, box = max(candidates, key=lambda pair: pair[0] * pair[1].area())
    shape = predictor(np.ascontiguousarray(rgb), box)
    points = np.array([[shape.part(i).x, shape.part(i).y] for i in range(68)], dtype=np.float64)
    return Detection(points, points, "dlib", float(np.clip(score + 0.5, 0.0, 1.0)))


DETECTORS = {"mediapipe": detect_mediapipe, "dlib": detect_dlib}

IBUG68_MIRROR = (
    *range(16, -1, -1),  # jaw contour
    *range(26, 16, -1),  # brows
    27, 28, 29, 30, 35, 34, 33, 32, 31,  # nose
    45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40,  # eyes
    54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55,  # outer lips
    64, 63, 62, 61, 60, 67, 66, 65,  # inner lips
)  # fmt: skip
"""The iBUG-68 id of each landmark's mirror image (the face's left and right swapped)."""

MIRROR_AGREEMENT = 0.25
"""The mirrored image's landmarks count only when their median distance to the image's own
is below this share of the outer eye-corner distance (else it found another face)."""


def detect_landmarks(rgb: np.ndarray, detector: str, min_confidence: float, mirror: bool) -> Detection:
    """Run ``detector`` on an (H, W, 3) uint8 RGB image; ScanError when no face is found.

    With ``mirror``, the detector also runs on the image flipped left to right, and each
    landmark is the mean of its own position and its mirror partner's, flipped back: a
    detector's leaning to one side of the face cancels. ``raw`` and the confidence stay
    the image's own.
    """
    if detector not in DETECTORS:
        raise ScanError(f"unknown landmark detector {detector!r}; choose from {', '.join(DETECTORS)}")
    detection = DETECTORS[detector](rgb, min_confidence)
    return with_mirror(detection, rgb, detector, min_confidence) if mirror else detection


def with_mirror(detection: Detection, rgb: np.ndarray, detector: str, min_confidence: float) -> Detection:
    """``detection`` (made on ``rgb``) averaged with the detection on ``rgb`` mirrored, as
    :func:`detect_landmarks` does with ``mirror``; unchanged when the mirror shows no face
    or another one."""
    try:
        flipped = DETECTORS[detector](np.ascontiguousarray(rgb[:, ::-1]), min_confidence)
    except ScanError:
        return detection
    # Pixel centres sit at integers, so x in a W-wide image mirrors to W - 1 - x.
    partner = flipped.ibug68[list(IBUG68_MIRROR)] * [-1.0, 1.0] + [rgb.shape[1] - 1, 0.0]
    eyes = np.linalg.norm(detection.ibug68[36] - detection.ibug68[45])
    if np.median(np.linalg.norm(partner - detection.ibug68, axis=1)) > MIRROR_AGREEMENT * eyes:
        return detection
    return dataclasses.replace(detection, ibug68=0.5 * (detection.ibug68 + partner))
