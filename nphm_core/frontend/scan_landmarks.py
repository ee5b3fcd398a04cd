"""The front half on one scan in memory: frontal render, landmarks, back-projection.

What the ``render``, ``landmarks`` and ``backproject`` stages do to a scan on disk, for a
scan a caller holds (the model's API fitting a mesh or a depth map): the same frontal
view, the same retries on colourless views when the detector is unsure, the same tests for
dropping a landmark and the same calibration onto the template's landmarks.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from nphm_core.frontend.backproject import lift_landmarks
from nphm_core.frontend.config import BackprojectParams, LandmarksParams
from nphm_core.frontend.landmarks.calibration import LandmarkCalibration, apply_calibration
from nphm_core.frontend.landmarks.views import FoundFace, find_face
from nphm_core.pipeline.errors import ScanError
from nphm_core.scans.render import RenderParams, frontal_camera, render_scan, screen_faces
from nphm_core.scans.scan_io import Scan


@dataclasses.dataclass
class ScanLandmarks:
    """iBUG-68 landmarks of one scan.

    Attributes:
        points: (68, 3) float64 scanner frame and units, NaN where dropped, as the detector
            placed them (iBUG-68 by MediaPipe's published mapping).
        template_points: (68, 3) the same moved onto the template's landmark convention by
            the calibration (what a similarity or fit to the template uses); ``points``
            without one.
        status: (68,) str, why each was kept or dropped (``ok``, ``missed``, ...).
        units: the scan's units (the declared ones, or the estimate under ``auto``).
        mm_per_unit_estimate: the estimate under ``auto``, else None.
        view: the view the face was found on.
    """

    points: np.ndarray
    template_points: np.ndarray
    status: np.ndarray
    units: str
    mm_per_unit_estimate: float | None
    view: FoundFace


def scan_landmarks(
    scan: Scan,
    units: str,
    canonical: np.ndarray,
    source: str,
    render: RenderParams | None = None,
    landmarks: LandmarksParams | None = None,
    backproject_params: BackprojectParams | None = None,
    calibration: LandmarkCalibration | None = None,
) -> ScanLandmarks:
    """Landmarks of a scan the way the front-half stages find them.

    Args:
        scan: the scan, scanner frame and units (with faces; colours optional).
        units: ``um``, ``mm``, ``cm``, ``m`` or ``auto``.
        canonical: (68, 3) the template's mean-face landmarks (NPHM units), for ``auto``.
        source: what the scan is, for messages.
        render, landmarks, backproject_params: the stages' sections (defaults when None).
        calibration: the detector's offsets from the template's landmarks (the landmarks
            stage's); None lifts them as detected.

    Raises:
        ScanError: no face on any view, the render shows nothing, or ambiguous units (one line).
    """
    render = render or RenderParams()
    landmarks = landmarks or LandmarksParams()
    if len(scan.faces) == 0:
        raise ScanError(f"{source}: has no faces to render; give its landmarks or a similarity")
    camera = frontal_camera(scan.vertices, render)
    image = render_scan(scan, camera, render.shading, key_light_deg=render.key_light_deg)
    if not (image.depth > 0).any():
        raise ScanError(f"{source}: the frontal render shows nothing")
    try:
        face = find_face(
            lambda: scan, (image, camera), render, landmarks.detector, landmarks.min_confidence,
            landmarks.confident, landmarks.retry, canonical, landmarks.mirror,
        )  # fmt: skip
    except ScanError as error:
        raise ScanError(f"{source}: {error}") from None
    surface = screen_faces(scan.vertices, scan.faces, face.camera)
    lifted, units, estimate = lift_landmarks(
        surface.raycaster_through(face.detection.ibug68), face.camera, face.render.depth, face.detection.ibug68,
        backproject_params or BackprojectParams(), units, canonical, source,
    )  # fmt: skip
    template = lifted.points
    if calibration is not None:
        template = apply_calibration(lifted.points, canonical, calibration.offsets(face.colours), surface.closest_points)
    return ScanLandmarks(lifted.points, template, lifted.status, units, estimate, face)
