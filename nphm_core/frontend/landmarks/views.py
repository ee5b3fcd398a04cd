"""Find the face on a scan as it comes: other shadings and orientations when the frontal
colour render shows none.

The render stage looks along the scanner's -z axis with the scan's own colours. Scans
from other sources break both assumptions: false colours or none (the detector sees no
skin), or other axes (z up with the face towards -y, ...). :func:`find_face` keeps the
frontal colour detection when the detector is sure of it; otherwise it renders the scan
without colours, shaded, from each of the six axis directions, tries four in-plane turns
of each image (the face mesh does not recover an upside-down face), and keeps the
detection the detector is most sure of. A retried view counts only when the detector is
sure of it (``confident``): a plain shaded ball scores about 0.5 on MediaPipe's face
detector, a colourless face about 0.85.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from nphm_core.core.errors import ScanError
from nphm_core.core.render import Camera, Render, RenderParams, frontal_camera, render_scan
from nphm_core.core.scan_io import Scan
from nphm_core.frontend.landmarks.detectors import Detection, detect_landmarks
from nphm_core.geometry.raycast import MeshRaycaster

FACING = {
    "+z": np.eye(3),
    "-z": np.diag([-1.0, 1.0, -1.0]),
    "+x": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
    "-x": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
    "+y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "-y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}
"""The face's direction in the scanner frame -> the rotation that turns it towards +z
(where :func:`~nphm_core.core.render.frontal_camera` looks from)."""

TURNS = (0, 1, 2, 3)
"""Quarter turns of the image (counter-clockwise) tried on each view."""

SHADED = 1.0
"""Full Lambert shading for the colourless renders: the geometry alone shows the face."""


@dataclasses.dataclass
class FoundFace:
    """A detection on one view of the scan.

    Attributes:
        detection: landmarks in the pixels of ``render`` (turns already undone).
        render: the view's image and depth (scan units).
        camera: the view's camera (scanner frame).
        facing: which scanner axis the face was found towards (``+z`` for the render stage's view).
        colours: whether the view shows colours of the scan (else grey, shaded: a
            retried view, or the render of a scan without colours).
        turns: quarter turns of the image under which the detector found the face.
        tried: how many views were tried.
        retried: the view is one of the retries, not the render stage's own.
    """

    detection: Detection
    render: Render
    camera: Camera
    facing: str
    colours: bool
    turns: int
    tried: int
    retried: bool

    def describe(self) -> dict:
        """The view, for the landmarks record."""
        return {
            "facing": self.facing, "colours": self.colours, "turns": self.turns, "tried": self.tried, "retried": self.retried,
        }


def shows_colours(render: Render) -> bool:
    """Whether a render shows any colour: a scan without colours renders grey (equal
    channels, up to rounding) wherever the scan is seen."""
    seen = render.rgb[render.depth > 0].astype(np.int16)
    return bool(len(seen)) and int(np.ptp(seen, axis=1).max()) > 2


def turned_camera(camera: Camera, rotation: np.ndarray) -> Camera:
    """``camera`` (looking at rotated points ``R x``) as a camera of the unrotated frame."""
    return dataclasses.replace(camera, rotation=camera.rotation @ rotation)


def unturn_pixels(pixels: np.ndarray, turns: int, width: int, height: int) -> np.ndarray:
    """(N, 2) pixel positions found on ``np.rot90(image, turns)`` -> positions on ``image``.

    Args:
        pixels: (N, 2) x right, y down, on the turned image.
        turns: counter-clockwise quarter turns applied to the image.
        width, height: size of the unturned image, px.
    """
    points = np.asarray(pixels, dtype=np.float64).copy()
    shapes = [(width, height) if k % 2 == 0 else (height, width) for k in range(turns)]
    for previous_width, _ in reversed(shapes):
        # np.rot90 sends (x, y) of an image w wide to (y, w - 1 - x).
        points = np.column_stack([previous_width - 1 - points[:, 1], points[:, 0]])
    return points


def detect_turned(rgb: np.ndarray, detector: str, min_confidence: float) -> tuple[Detection, int] | None:
    """The most confident detection over the quarter turns of ``rgb``, pixels unturned."""
    height, width = rgb.shape[:2]
    best = None
    for turns in TURNS:
        try:
            detection = detect_landmarks(np.rot90(rgb, turns), detector, min_confidence)
        except ScanError:
            continue
        if best is None or detection.confidence > best[0].confidence:
            detection.ibug68 = unturn_pixels(detection.ibug68, turns, width, height)
            detection.raw = unturn_pixels(detection.raw, turns, width, height)
            best = (detection, turns)
    return best


def find_face(
    load: Callable[[], Scan],
    first: tuple[Render, Camera],
    params: RenderParams,
    detector: str,
    min_confidence: float,
    confident: float,
    retry: bool,
) -> FoundFace:
    """The detection on the render stage's view, or on the best retried view.

    Args:
        load: gives the raw scan (scanner frame and units); called only for a retry, so
            a confident first view never reads a large scan.
        first: the render stage's image and camera (frontal, the scan's colours).
        params: the render stage's image size and framing, for the retried views.
        detector: ``mediapipe`` or ``dlib``.
        min_confidence: the detector's own threshold.
        confident: keep the first view without retrying at this confidence or more; a
            retried view counts only at this confidence or more.
        retry: try the other views when the first is not confident.

    Raises:
        ScanError: no view shows a face.
    """
    render, camera = first
    found = []
    try:
        detection = detect_landmarks(render.rgb, detector, min_confidence)
        found.append(FoundFace(detection, render, camera, "+z", shows_colours(render), 0, 1, False))
    except ScanError:
        pass
    if found and (found[0].detection.confidence >= confident or not retry):
        return found[0]
    if not retry:
        raise ScanError(f"no face found by {detector} (landmarks.retry is off)")
    scan = load()
    colourless = Scan(vertices=scan.vertices, faces=scan.faces)
    raycaster = MeshRaycaster(scan.vertices, scan.faces)
    tried, best_unsure = 1, 0.0
    for facing, rotation in FACING.items():
        view = turned_camera(frontal_camera(scan.vertices @ rotation.T, params), rotation)
        image = render_scan(colourless, view, SHADED, raycaster, params.key_light_deg)
        tried += len(TURNS)
        best = detect_turned(image.rgb, detector, min_confidence)
        if best is None:
            continue
        if best[0].confidence >= confident:
            found.append(FoundFace(best[0], image, view, facing, False, best[1], 0, True))
        else:
            best_unsure = max(best_unsure, best[0].confidence)
    if not found:
        raise ScanError(
            f"no face found by {detector} on the colour render nor on {tried - 1} colourless views "
            f"({len(FACING)} directions x {len(TURNS)} turns; the best scored {best_unsure:.2f}, "
            f"below landmarks.confident {confident})"
        )
    retried = [face for face in found if face.retried]
    winner = max(retried, key=lambda face: face.detection.confidence) if retried else found[0]
    winner.tried = tried
    return winner
