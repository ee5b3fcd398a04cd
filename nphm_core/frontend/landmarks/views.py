"""Find the face on a scan as it comes: other shadings and orientations when the frontal
colour render shows none.

The render stage looks along the scanner's -z axis with the scan's own colours. Scans
from other sources break both assumptions: false colours or none (the detector sees no
skin), or other axes (z up with the face towards -y, ...). :func:`find_face` keeps the
frontal colour detection when the detector is sure of it; otherwise it renders the scan
without colours, shaded, from each of the six axis directions, tries four in-plane turns
of each image (the face mesh does not recover an upside-down face), and keeps the
detection the detector is most sure of; a scan with colours is tried with them too, since
real colours are the detector's best cue on a scan that only lies in other axes. A
retried view counts only when the detector is sure of it (``confident``): a plain shaded
ball scores about 0.5 on MediaPipe's face detector, a colourless face about 0.85.

A face found turned far from its view (a head scanned in near profile, or at an angle
between the axes) is then looked at head-on: its landmarks, lifted on the view's depth
and matched to the template's, give the face's direction and up; a view along them is
rendered, and its detection replaces the oblique one when the detector is sure of it. A
synthetic head turned 72 deg from the camera, found at 0.84 on the frontal view, fitted
4.1 mm off (FLAME fit, scan to model); from its head-on view, 0.16 mm.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from nphm_core.frontend.landmarks.detectors import Detection, detect_landmarks, with_mirror
from nphm_core.geometry.angles import angle_between_deg
from nphm_core.geometry.raycast import MeshRaycaster
from nphm_core.geometry.similarity import Similarity, umeyama
from nphm_core.pipeline.errors import ScanError
from nphm_core.scans.morphable import LANDMARKS_USED
from nphm_core.scans.render import Camera, Render, RenderParams, frontal_camera, render_scan
from nphm_core.scans.scan_io import Scan

FACING = {
    "+z": np.eye(3),
    "-z": np.diag([-1.0, 1.0, -1.0]),
    "+x": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
    "-x": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
    "+y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "-y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}
"""The face's direction in the scanner frame -> the rotation that turns it towards +z
(where :func:`~nphm_core.scans.render.frontal_camera` looks from)."""

TURNS = (0, 1, 2, 3)
"""Quarter turns of the image (counter-clockwise) tried on each view."""

SHADED = 1.0
"""Full Lambert shading for the colourless renders: the geometry alone shows the face."""

AIM_DEG = 35.0
"""A face turned more than this from its view is rendered again, head-on (the simulated
scanners' poses stay within ~25 deg: their scans keep their views)."""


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


def detect_turned(rgb: np.ndarray, detector: str, min_confidence: float, mirror: bool) -> tuple[Detection, int] | None:
    """The most confident detection over the quarter turns of ``rgb``, pixels unturned; with
    ``mirror`` only the chosen turn is also detected mirrored (mirroring keeps the
    confidence, which alone chooses the turn)."""
    height, width = rgb.shape[:2]
    best = None
    for turns in TURNS:
        image = np.ascontiguousarray(np.rot90(rgb, turns))
        try:
            detection = detect_landmarks(image, detector, min_confidence, mirror=False)
        except ScanError:
            continue
        if best is None or detection.confidence > best[0].confidence:
            best = (detection, turns, image)
    if best is None:
        return None
    detection, turns, image = best
    if mirror:
        detection = with_mirror(detection, image, detector, min_confidence)
    detection.ibug68 = unturn_pixels(detection.ibug68, turns, width, height)
    detection.raw = unturn_pixels(detection.raw, turns, width, height)
    return detection, turns


def lift_on_view(detection: Detection, render: Render, camera: Camera) -> np.ndarray:
    """(68, 3) the iBUG landmarks on the view's depth (scanner frame), NaN off the surface."""
    pixels = detection.ibug68
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] <= camera.width - 1) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= camera.height - 1)
    columns = np.clip(np.rint(pixels[:, 0]).astype(int), 0, camera.width - 1)
    rows = np.clip(np.rint(pixels[:, 1]).astype(int), 0, camera.height - 1)
    depth = np.where(inside, render.depth[rows, columns], 0.0).astype(np.float64)
    points = camera.centre + camera.pixel_rays(pixels) * depth[:, None]
    points[depth <= 0] = np.nan
    return points


def face_similarity(lifted: np.ndarray, canonical: np.ndarray) -> Similarity | None:
    """The similarity from the canonical frame (+z out of the face, +y up) onto the scan's
    face: the template's landmarks fitted onto the lifted ones, refitted without the ones
    far off (a landmark on a hole's rim or on the hair behind it).

    Args:
        lifted: (68, 3) scanner frame and units, NaN where off the surface.
        canonical: (68, 3) the template's landmarks, canonical frame.

    Returns:
        canonical -> scanner frame, or None with fewer than 8 of the used landmarks on the
        surface.
    """
    valid = LANDMARKS_USED[np.isfinite(lifted[LANDMARKS_USED]).all(axis=1)]
    if len(valid) < 8:
        return None
    for _ in range(3):
        fit = umeyama(canonical[valid], lifted[valid])
        residual = np.linalg.norm(fit.apply(canonical[valid]) - lifted[valid], axis=1)
        kept = valid[residual <= 3.0 * np.median(residual)]
        if len(kept) == len(valid) or len(kept) < 8:
            break
        valid = kept
    return fit


def face_orientation(lifted: np.ndarray, canonical: np.ndarray) -> np.ndarray | None:
    """(3, 3) the rotation of :func:`face_similarity`, or None where it has none."""
    fit = face_similarity(lifted, canonical)
    return None if fit is None else fit.rotation


def head_on_frame(face: FoundFace, canonical: np.ndarray | None) -> np.ndarray | None:
    """The rotation that turns the face towards +z with its up along +y (rows: the face's
    right, up and forward in the scanner frame) when the face is turned more than
    :data:`AIM_DEG` from its view; None when it is not, or its orientation is unknown."""
    if canonical is None:
        return None
    lifted = lift_on_view(face.detection, face.render, face.camera)
    rotation = face_orientation(lifted, canonical)
    if rotation is None:
        return None
    sight = face.camera.centre - np.nanmean(lifted[LANDMARKS_USED], axis=0)
    angle = angle_between_deg(rotation[:, 2], sight)
    return rotation.T if angle > AIM_DEG else None


def aim_at_face(
    scan: Scan,
    face: FoundFace,
    frame: np.ndarray,
    params: RenderParams,
    detector: str,
    min_confidence: float,
    confident: float,
    raycaster: MeshRaycaster | None,
    mirror: bool,
) -> FoundFace | None:
    """A confident detection on the view along ``frame`` (:func:`head_on_frame` of
    ``face``), shaded as ``face``'s view was, or None."""
    view = turned_camera(frontal_camera(scan.vertices @ frame.T, params), frame)
    image = render_view(scan, view, face.colours, params, raycaster)
    try:
        detection = detect_landmarks(image.rgb, detector, min_confidence, mirror)
    except ScanError:
        return None
    if detection.confidence < confident:
        return None
    return FoundFace(detection, image, view, "aimed", face.colours, 0, face.tried + 1, True)


def render_view(scan: Scan, view: Camera, colours: bool, params: RenderParams, raycaster: MeshRaycaster | None) -> Render:
    """The scan on ``view`` with its colours (the render stage's shading) or grey, fully
    shaded; cast with ``raycaster`` (many views of one scan) or rasterised (None)."""
    if colours:
        return render_scan(scan, view, params.shading, raycaster, key_light_deg=params.key_light_deg)
    return render_scan(Scan(vertices=scan.vertices, faces=scan.faces), view, SHADED, raycaster, key_light_deg=params.key_light_deg)


def find_face(
    load: Callable[[], Scan],
    first: tuple[Render, Camera],
    params: RenderParams,
    detector: str,
    min_confidence: float,
    confident: float,
    retry: bool,
    canonical: np.ndarray | None,
    mirror: bool,
) -> FoundFace:
    """The detection on the render stage's view, or on the best retried view.

    Args:
        load: gives the raw scan (scanner frame and units); called only for a retry or
            a head-on view, so a confident frontal first view never reads a large scan.
        first: the render stage's image and camera (frontal, the scan's colours).
        params: the render stage's image size and framing, for the retried views.
        detector: ``mediapipe`` or ``dlib``.
        min_confidence: the detector's own threshold.
        confident: keep the first view without retrying at this confidence or more; a
            retried view counts only at this confidence or more.
        retry: try the other views when the first is not confident, and the head-on view
            when the face is turned away from the one it was found on.
        canonical: (68, 3) the template's landmarks (canonical frame), which tell how the
            face is turned; without them no head-on view is tried.
        mirror: average each detection with the one on its mirrored image
            (:func:`~nphm_core.frontend.landmarks.detectors.detect_landmarks`).

    Raises:
        ScanError: no view shows a face.
    """
    render, camera = first
    found = []
    try:
        detection = detect_landmarks(render.rgb, detector, min_confidence, mirror)
        found.append(FoundFace(detection, render, camera, "+z", shows_colours(render), 0, 1, False))
    except ScanError:
        pass
    if found and not retry:
        return found[0]
    if not retry:
        raise ScanError(f"no face found by {detector} (landmarks.retry is off)")
    if found and found[0].detection.confidence >= confident:
        frame = head_on_frame(found[0], canonical)
        if frame is None:
            return found[0]
        scan = load()
        # One view: rasterised, no ray-casting scene over the whole scan.
        aimed = aim_at_face(scan, found[0], frame, params, detector, min_confidence, confident, None, mirror)
        return aimed or found[0]
    scan = load()
    raycaster = MeshRaycaster(scan.vertices, scan.faces)
    shadings = (False, True) if scan.vertex_colors is not None or scan.texture is not None else (False,)
    tried, best_unsure = 1, 0.0
    for facing, rotation in FACING.items():
        view = turned_camera(frontal_camera(scan.vertices @ rotation.T, params), rotation)
        for colours in shadings:
            image = render_view(scan, view, colours, params, raycaster)
            tried += len(TURNS)
            best = detect_turned(image.rgb, detector, min_confidence, mirror)
            if best is None:
                continue
            if best[0].confidence >= confident:
                found.append(FoundFace(best[0], image, view, facing, colours, best[1], 0, True))
            else:
                best_unsure = max(best_unsure, best[0].confidence)
    if not found:
        raise ScanError(
            f"no face found by {detector} on the first render nor on {tried - 1} retried views "
            f"({len(FACING)} directions x {len(TURNS)} turns, {' and '.join('colour' if c else 'grey' for c in shadings)}; "
            f"the best scored {best_unsure:.2f}, below landmarks.confident {confident})"
        )
    retried = [face for face in found if face.retried]
    winner = max(retried, key=lambda face: face.detection.confidence) if retried else found[0]
    winner.tried = tried
    frame = head_on_frame(winner, canonical)
    aimed = None if frame is None else aim_at_face(scan, winner, frame, params, detector, min_confidence, confident, raycaster, mirror)
    return aimed or winner
