"""Per-scan work of the front half of registration: render, landmarks, backproject, rigid_align.

Each step reads one scan's upstream artifacts through the :class:`Layout`, writes its
own artifacts atomically, and returns a few key numbers for the stage report. Steps are
picklable dataclasses so the runner can ship them to worker processes or Dask.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
from collections.abc import Callable

import cv2
import numpy as np

from nphm_core.frontend.alignment import align_landmarks
from nphm_core.frontend.backproject import check_units, lift_landmarks
from nphm_core.frontend.config import BackprojectParams, LandmarksParams, RigidAlignParams
from nphm_core.frontend.landmarks.calibration import LandmarkCalibration, apply_calibration, calibrate_landmarks
from nphm_core.frontend.landmarks.views import find_face
from nphm_core.geometry.raycast import MeshRaycaster
from nphm_core.geometry.similarity import Similarity
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT, MM_PER_UNIT, NPHM_UNITS_PER_METRE
from nphm_core.pipeline.atomic import atomic_path, write_json
from nphm_core.pipeline.errors import ScanError
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.runner import fingerprint
from nphm_core.scans.morphable import LANDMARKS_USED, load_model_cached
from nphm_core.scans.previews import depth_to_rgb, draw_points, save_png, side_by_side
from nphm_core.scans.render import Camera, Render, RenderParams, frontal_camera, render_scan, screen_faces
from nphm_core.scans.scan_io import Scan, load_scan

logger = logging.getLogger(__name__)


def scan_origin(layout: Layout, scan_id: ScanId) -> str:
    """The acquired scan's path and, when the folder source acquired it, the user's file it
    came from (``data.root/<subject>/<expression>/scan.ply``): what a unit error names,
    since the fix is in that file or in ``data.scan_units``."""
    mesh = layout.scan_mesh(scan_id)
    record = layout.record("acquire", scan_id)
    source = json.loads(record.read_text()).get("values", {}).get("source_file") if record.is_file() else None
    return f"{mesh} (from data.root/{source})" if source else str(mesh)


def read_rgb(path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ScanError(f"{path}: cannot read image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


@dataclasses.dataclass(frozen=True)
class RenderStep:
    layout: Layout
    params: RenderParams

    def __call__(self, scan_id: ScanId) -> dict:
        scan = load_scan(self.layout.scan_mesh(scan_id))
        camera = frontal_camera(scan.vertices, self.params)
        image = self.image(scan, camera)
        coverage = float((image.depth > 0).mean())
        if coverage < 0.01:
            raise ScanError(f"{self.layout.scan_mesh(scan_id)}: the frontal render shows almost nothing ({coverage:.1%} of pixels)")
        save_png(self.layout.render_rgb(scan_id), image.rgb)
        with atomic_path(self.layout.render_depth(scan_id)) as tmp:
            np.save(tmp, image.depth)
        camera.save(self.layout.camera(scan_id))
        save_png(self.layout.preview("render", scan_id), side_by_side(image.rgb, depth_to_rgb(image.depth), labels=["colour", "depth (near = bright)"]))
        return {"coverage": coverage, "scan_vertices": len(scan.vertices)}

    def image(self, scan: Scan, camera: Camera) -> Render:
        """The view, rasterised: one frame needs no ray-casting scene over the whole scan."""
        return render_scan(scan, camera, self.params.shading, key_light_deg=self.params.key_light_deg)


@dataclasses.dataclass(frozen=True)
class LandmarkStep:
    layout: Layout
    params: LandmarksParams
    render: RenderParams

    def __call__(self, scan_id: ScanId) -> dict:
        first = (
            Render(read_rgb(self.layout.render_rgb(scan_id)), np.load(self.layout.render_depth(scan_id))),
            Camera.load(self.layout.camera(scan_id)),
        )
        params = self.params
        try:
            face = find_face(
                functools.partial(load_scan, self.layout.scan_mesh(scan_id)), first, self.render, params.detector,
                params.min_confidence, params.confident, params.retry, canonical_landmarks(self.layout), params.mirror,
            )
        except ScanError as error:
            raise ScanError(f"{self.layout.scan_mesh(scan_id)}: {error}") from None
        if face.retried:
            save_png(self.layout.retried_view(scan_id, "rgb.png"), face.render.rgb)
            with atomic_path(self.layout.retried_view(scan_id, "depth.npy")) as tmp:
                np.save(tmp, face.render.depth)
            face.camera.save(self.layout.retried_view(scan_id, "camera.json"))
        else:
            for part in VIEW_PARTS:
                self.layout.retried_view(scan_id, part).unlink(missing_ok=True)
        detection = face.detection
        write_json(
            self.layout.landmarks_2d(scan_id),
            {
                "detector": detection.detector,
                "confidence": detection.confidence,
                "view": face.describe(),
                "ibug68_px": detection.ibug68,
                "raw_px": detection.raw,
            },
        )
        preview = draw_points(face.render.rgb, detection.ibug68[LANDMARKS_USED], (0, 255, 0))
        preview = draw_points(preview, detection.ibug68[:17], (255, 200, 0))
        save_png(self.layout.preview("landmarks", scan_id), preview)
        return {"detector": detection.detector, "confidence": detection.confidence, **face.describe()}


VIEW_PARTS = ("rgb.png", "depth.npy", "camera.json")


def write_landmark_calibration(
    layout: Layout, params: LandmarksParams, render: RenderParams, seed: int, computation: str = ""
) -> LandmarkCalibration:
    """Measure the detector's offsets on the template's heads and save them for backproject.

    The measurement (16 renders and 32 detections by default) is kept while the template
    model's bytes, the sections, the seed and ``computation`` (the stage's code hash) are
    those it was made with, so a rerun over unchanged inputs does not repeat it.
    """
    path = layout.landmark_calibration()
    template = hashlib.sha256(layout.template_model().read_bytes()).hexdigest()[:16]
    key = fingerprint(params, render, seed, computation, template)
    if path.exists():
        kept = json.loads(path.read_text())
        if kept.get("fingerprint") == key:
            logger.info("landmark calibration unchanged (%s): reusing %s", key, path)
            return LandmarkCalibration.from_json(kept)
    calibration = calibrate_landmarks(load_model_cached(layout.template_model()), render, params, seed)
    write_json(path, {**calibration.to_json(), "fingerprint": key})
    return calibration


def read_landmark_calibration(layout: Layout) -> LandmarkCalibration:
    """The ``landmarks`` stage's calibration; none (with a warning) where an older run wrote none."""
    path = layout.landmark_calibration()
    if not path.exists():
        logger.warning("%s is missing: landmarks are lifted without the template calibration (rerun the landmarks stage)", path)
        return LandmarkCalibration.none()
    return LandmarkCalibration.from_json(json.loads(path.read_text()))


@dataclasses.dataclass
class LandmarkView:
    """The view the landmarks were found on: rgb (H, W, 3) uint8, depth (H, W) float32 scan
    units (0 where empty), its camera (scanner frame), and whether it shows the scan's colours."""

    rgb: np.ndarray
    depth: np.ndarray
    camera: Camera
    colours: bool


def read_view(layout: Layout, scan_id: ScanId) -> LandmarkView:
    """The render stage's view, or the landmarks stage's retried one when it found the face there."""
    view = json.loads(layout.landmarks_2d(scan_id).read_text()).get("view", {})
    if view.get("retried"):
        paths = [layout.retried_view(scan_id, part) for part in VIEW_PARTS]
    else:
        paths = [layout.render_rgb(scan_id), layout.render_depth(scan_id), layout.camera(scan_id)]
    return LandmarkView(read_rgb(paths[0]), np.load(paths[1]), Camera.load(paths[2]), bool(view.get("colours", True)))


@dataclasses.dataclass(frozen=True)
class BackprojectStep:
    layout: Layout
    params: BackprojectParams
    scan_units: str
    calibration: LandmarkCalibration

    def __call__(self, scan_id: ScanId) -> dict:
        scan = load_scan(self.layout.scan_mesh(scan_id))
        view = read_view(self.layout, scan_id)
        pixels = np.asarray(json.loads(self.layout.landmarks_2d(scan_id).read_text())["ibug68_px"], dtype=np.float64)
        through_pixels, closest = self.surfaces(scan, view.camera, pixels)
        canonical = canonical_landmarks(self.layout)
        lifted, units, estimate = lift_landmarks(
            through_pixels, view.camera, view.depth, pixels, self.params, self.scan_units, canonical,
            scan_origin(self.layout, scan_id),
        )  # fmt: skip
        offsets = self.calibration.offsets(view.colours)
        template = apply_calibration(lifted.points, canonical, offsets, closest)
        shift_mm = np.linalg.norm(template - lifted.points, axis=1)[LANDMARKS_USED] * MM_PER_UNIT[units]
        write_json(
            self.layout.landmarks_3d(scan_id),
            {
                "units": units,
                "declared_units": self.scan_units,
                "mm_per_unit_estimate": estimate,
                "calibrated": None if offsets is None else "colour" if view.colours else "grey",
                "points": np.where(np.isnan(lifted.points), None, lifted.points).tolist(),
                "template_points": np.where(np.isnan(template), None, template).tolist(),
                "status": lifted.status,
            },
        )
        pixels_kept, _ = view.camera.project(np.nan_to_num(lifted.points[lifted.valid]))
        save_png(self.layout.preview("backproject", scan_id), draw_points(view.rgb, pixels_kept, (0, 255, 0)))
        counts = lifted.counts()
        used = lifted.valid[LANDMARKS_USED]
        values = {
            "used_valid": int(used.sum()), "dropped": {k: v for k, v in counts.items() if k != "ok"}, "units": units,
            "calibration_shift_mm_median": float(np.nanmedian(shift_mm)) if np.isfinite(shift_mm).any() else None,
        }  # fmt: skip
        return values if estimate is None else {**values, "mm_per_unit_estimate": estimate}

    def surfaces(
        self, scan: Scan, camera: Camera, pixels: np.ndarray
    ) -> tuple[MeshRaycaster, Callable[[np.ndarray, np.ndarray], np.ndarray]]:
        """A ray caster for the landmark rays through (68, 2) ``pixels``, and the closest
        surface points of the calibrated landmarks (given bounds): each from only the faces
        that can matter to them, so no scene over the whole scan is built."""
        surface = screen_faces(scan.vertices, scan.faces, camera)
        return surface.raycaster_through(pixels), surface.closest_points


def read_lifted(layout: Layout, scan_id: ScanId, detected: bool = False) -> tuple[np.ndarray, str]:
    """(68, 3) back-projected landmarks (NaN where dropped) and their units (the declared
    ``data.scan_units``, or the one estimated for ``auto``).

    The landmarks on the template's convention (``template_points``: moved by the landmarks
    stage's calibration; what the registration fits the template's landmarks to), or with
    ``detected`` the detector's own (``points``: iBUG-68 as MediaPipe's published mapping
    places them)."""
    data = json.loads(layout.landmarks_3d(scan_id).read_text())
    rows = data["points"] if detected else data.get("template_points", data["points"])
    points = np.array([[np.nan] * 3 if p is None else p for p in rows], dtype=np.float64)
    return points, data["units"]


def canonical_landmarks(layout: Layout) -> np.ndarray:
    """(68, 3) the template model's mean-face landmarks in the canonical NPHM frame."""
    model = load_model_cached(layout.template_model())
    return NPHM_UNITS_PER_METRE * model.landmarks(model.v_template)


@dataclasses.dataclass(frozen=True)
class RigidAlignStep:
    layout: Layout
    params: RigidAlignParams

    def __call__(self, scan_id: ScanId) -> dict:
        target = canonical_landmarks(self.layout)
        points, units = read_lifted(self.layout, scan_id)
        fit, used = align_landmarks(points, target, self.params, str(self.layout.landmarks_3d(scan_id)))
        transform = fit.transform
        check_units(transform.scale, units, scan_origin(self.layout, scan_id))
        residual_mm = fit.residuals[fit.inliers] * MM_PER_CANONICAL_UNIT
        write_json(
            self.layout.transform(scan_id),
            {
                "maps": "raw scan -> NPHM canonical frame: x' = s R x + t",
                **transform.to_json(),
                "landmark_ids": used,
                "inliers": fit.inliers,
                "residual_mm": fit.residuals * MM_PER_CANONICAL_UNIT,
            },
        )
        self._preview(scan_id, transform, points[used], target[used])
        return {"inliers": int(fit.inliers.sum()), "residual_mm_median": float(np.median(residual_mm)), "scale": transform.scale}

    def _preview(self, scan_id: ScanId, transform: Similarity, lifted: np.ndarray, target: np.ndarray) -> None:
        """The frontal render with the canonical mean-face landmarks mapped back onto the
        scan (green) beside the scan's own landmarks (red): they coincide when aligned."""
        view = read_view(self.layout, scan_id)
        camera, rgb = view.camera, view.rgb
        template_on_scan = (target - transform.translation) @ transform.rotation / transform.scale
        image = draw_points(rgb, camera.project(template_on_scan)[0], (0, 255, 0))
        image = draw_points(image, camera.project(lifted)[0], (255, 0, 0), radius=2)
        save_png(self.layout.preview("rigid_align", scan_id), image)


def read_transform(layout: Layout, scan_id: ScanId) -> Similarity:
    return Similarity.from_json(json.loads(layout.transform(scan_id).read_text()))


def load_aligned_scan(layout: Layout, scan_id: ScanId) -> Scan:
    """The raw scan moved by rigid_align's transform into the landmark frame, where the
    FLAME fit starts: computed when read, as no stage keeps a second copy of each scan."""
    scan = load_scan(layout.scan_mesh(scan_id))
    return dataclasses.replace(scan, vertices=read_transform(layout, scan_id).apply(scan.vertices))
