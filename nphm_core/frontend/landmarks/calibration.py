"""The detector's landmarks moved onto the template's landmark convention.

Where a detector puts a landmark and where the template's landmark embedding puts it differ
by a convention: MediaPipe's brows on a grey render sit ~8 mm from the template's, its nose
wings a few mm. The FLAME-format fit pulls the template's landmarks onto the detected
ones, so that difference becomes a wrong shape and a slid correspondence. It is mostly the
same on every head (on ICT-FaceKit's heads drawn at N(0, 1): 2.0 mm of the median error
constant, 1.0 mm left once it is removed), so it is measured once on heads of the template
itself and taken off every scan's landmarks:

1. :func:`calibrate_landmarks` renders ``heads`` heads of the template (its mean face and
   identities drawn at N(0, 1), neutral expression, frontal) as the render stage renders
   a scan, once with the template's colours and once grey, detects their landmarks, lifts
   them on the view's depth and keeps the mean offset from each lifted landmark to the
   template's own (canonical frame, NPHM units), per shading.
2. :func:`apply_calibration` turns a scan's offsets into its frame by the similarity from
   the template's landmarks onto the scan's lifted ones, adds them, and puts each landmark
   back on the scan's surface (its closest point).

Only the template is read: a scan's truth never is.
"""
from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import numpy as np

from nphm_core.frontend.config import LandmarksParams
from nphm_core.frontend.landmarks.detectors import detect_landmarks
from nphm_core.frontend.landmarks.views import face_similarity
from nphm_core.geometry.raycast import MeshRaycaster
from nphm_core.geometry.units import MM_PER_METRE, NPHM_UNITS_PER_METRE
from nphm_core.pipeline.errors import ScanError
from nphm_core.scans.morphable import MorphableModel
from nphm_core.scans.render import Camera, RenderParams, frontal_camera, render_scan
from nphm_core.scans.scan_io import Scan

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class LandmarkCalibration:
    """Per-landmark offsets from the detector's lifted landmarks to the template's.

    Attributes:
        colour: (68, 3) float64 canonical frame, NPHM units, for views that show the scan's
            colours; None when the template has no colours (or no head was found on them).
        grey: (68, 3) the same for colourless views; None when no head was found.
        heads: how many template heads each offset averages (found ones), per shading.
    """

    colour: np.ndarray | None
    grey: np.ndarray | None
    heads: dict[str, int]

    @classmethod
    def none(cls) -> LandmarkCalibration:
        """No correction (``landmarks.calibration_heads: 0``)."""
        return cls(None, None, {"colour": 0, "grey": 0})

    def offsets(self, colours: bool) -> np.ndarray | None:
        """(68, 3) the offsets for a view with or without the scan's colours, or None."""
        return self.colour if colours else self.grey

    def to_json(self) -> dict:
        as_list = lambda offsets: None if offsets is None else offsets.tolist()  # noqa: E731
        return {"frame": "canonical NPHM units", "heads": self.heads, "colour": as_list(self.colour), "grey": as_list(self.grey)}

    @classmethod
    def from_json(cls, data: dict) -> LandmarkCalibration:
        as_array = lambda offsets: None if offsets is None else np.asarray(offsets, dtype=np.float64)  # noqa: E731
        return cls(as_array(data["colour"]), as_array(data["grey"]), dict(data["heads"]))


def calibrate_landmarks(model: MorphableModel, render: RenderParams, landmarks: LandmarksParams, seed: int) -> LandmarkCalibration:
    """Measure the detector's offsets from the template's landmarks on the template's heads.

    Args:
        model: the template (FLAME-format, metres, its landmark embedding).
        render: the render stage's section (image size, framing, shading, key light).
        landmarks: the landmarks stage's section: the detector, its threshold and mirroring
            as the scans get them, and ``calibration_heads``, the mean face and
            ``calibration_heads - 1`` identities drawn at N(0, 1) (0 gives no correction).
        seed: draws the identities.

    Returns:
        The mean offsets per shading, over the heads the detector found a face on.
    """
    heads = landmarks.calibration_heads
    if heads == 0:
        return LandmarkCalibration.none()
    rng = np.random.default_rng(seed)
    shapes = [np.zeros(model.num_shape)] + [rng.normal(0.0, 1.0, model.num_shape) for _ in range(heads - 1)]
    shadings = {"colour": model.vertex_colors, "grey": None} if model.vertex_colors is not None else {"grey": None}
    offsets: dict[str, list[np.ndarray]] = {name: [] for name in shadings}
    for shape in shapes:
        vertices = model.shaped_vertices(shape)
        own = model.landmarks(vertices) * NPHM_UNITS_PER_METRE
        for name, colours in shadings.items():
            # Millimetres, as a scan is rendered: the framing and the light do not depend on units.
            head = Scan(vertices=vertices * MM_PER_METRE, faces=model.faces, vertex_colors=colours)
            camera = frontal_camera(head.vertices, render)
            raycaster = MeshRaycaster(head.vertices, head.faces)
            view = render_scan(head, camera, render.shading, raycaster, key_light_deg=render.key_light_deg)
            try:
                detection = detect_landmarks(view.rgb, landmarks.detector, landmarks.min_confidence, landmarks.mirror)
            except ScanError:
                continue
            offsets[name].append(own - _lift(raycaster, camera, detection.ibug68) / MM_PER_METRE * NPHM_UNITS_PER_METRE)
    found = {name: len(rows) for name, rows in offsets.items()}
    if not any(found.values()):
        raise ScanError(f"landmark calibration: {landmarks.detector} found no face on any of the template's {heads} heads")
    mean = {name: _mean_offsets(rows) for name, rows in offsets.items()}
    logger.info("landmark calibration on %s template heads: %s", heads, found)
    return LandmarkCalibration(mean.get("colour"), mean.get("grey"), {"colour": found.get("colour", 0), "grey": found["grey"]})


def _lift(raycaster: MeshRaycaster, camera: Camera, pixels: np.ndarray) -> np.ndarray:
    """(68, 3) the first surface point along each landmark's pixel ray, NaN where it misses."""
    rays = camera.pixel_rays(pixels)
    hits = raycaster.cast(np.broadcast_to(camera.centre, rays.shape), rays)
    return camera.centre + rays * np.where(hits.hit, hits.t, np.nan)[:, None]


def _mean_offsets(rows: list[np.ndarray]) -> np.ndarray | None:
    """(68, 3) the mean over the heads, 0 where a landmark was never on a head's surface."""
    if not rows:
        return None
    stacked = np.stack(rows)
    seen = np.isfinite(stacked).all(axis=2)
    total = np.where(seen[..., None], stacked, 0.0).sum(axis=0)
    return total / np.maximum(seen.sum(axis=0), 1)[:, None]


def apply_calibration(
    lifted: np.ndarray,
    canonical: np.ndarray,
    offsets: np.ndarray | None,
    closest: Callable[[np.ndarray, np.ndarray], np.ndarray],
) -> np.ndarray:
    """A scan's lifted landmarks moved by the calibration's offsets, back on its surface.

    Args:
        lifted: (68, 3) float64 back-projected landmarks, scanner frame and units, NaN
            where dropped.
        canonical: (68, 3) the template's mean-face landmarks, canonical frame, NPHM units.
        offsets: (68, 3) :meth:`LandmarkCalibration.offsets` for the scan's view, or None.
        closest: the scan's closest surface points of (M, 3) points, given (M,) upper
            bounds of their distances (:meth:`ScreenFaces.closest_points
            <nphm_core.geometry.rasterise.ScreenFaces.closest_points>`, or a ray caster's
            :func:`~nphm_core.geometry.raycast.closest_points` over the whole scan).

    Returns:
        (68, 3) the corrected landmarks (NaN where ``lifted`` is); ``lifted`` itself when
        there are no offsets or too few landmarks to place them.
    """
    similarity = None if offsets is None else face_similarity(lifted, canonical)
    if similarity is None:
        return lifted
    moved = lifted + similarity.scale * offsets @ similarity.rotation.T
    seen = np.isfinite(moved).all(axis=1)
    corrected = np.full_like(lifted, np.nan)
    if seen.any():
        # Each lifted landmark lies on the surface, so the surface is within its shift.
        shift = np.linalg.norm(moved[seen] - lifted[seen], axis=1)
        corrected[seen] = closest(moved[seen], shift)
    return corrected
