"""Metrics of the registration stages: the FLAME-format fit and the ARAP refinement.

The figures every source has, from the scan alone: how far the scan lies from the fitted
surface over the face (scan points the colour hair mask did not flag, whose closest
fitted triangle is a face triangle) and how far the fitted landmarks are from the
back-projected ones. Where a simulated scanner wrote ground truth, the correspondence
errors against the true surface are added. Distances are in the scan's own frame and
millimetres (through the inverse of the canonical similarity and the scan's units).
"""

from __future__ import annotations

import numpy as np

from nphm_core.frontend.metrics import RIGID_ERRORS, rigid_errors
from nphm_core.frontend.steps import read_lifted
from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.geometry.units import MM_PER_UNIT
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.pipeline.runner import StageReport
from nphm_core.pipeline.stage_metrics import ok_scans, percentile, read_truth
from nphm_core.registration.arap_refine import registration_topology
from nphm_core.scans.canonical import read_canonical_transform
from nphm_core.scans.morphable import LANDMARKS_USED, Region, template_model
from nphm_core.scans.scan_io import load_scan

BEYOND_MM = 1.0
"""A registration's face vertex farther than this from the scan counts as off the scan."""


class ScanFrame:
    """One scan's raw vertices, hair flags and the way from the canonical frame back to it.

    Attributes:
        scan: the raw scan, scanner frame, scan units.
        points: (N, 3) its vertices.
        hair: (N,) bool, flagged by flame_fit's colour hair mask (all False without one).
        mm_per_unit: millimetres per scan unit.
        lifted: (68, 3) back-projected landmarks, scan units, NaN where dropped.
    """

    def __init__(self, layout: Layout, scan_id: ScanId):
        self.transform = read_canonical_transform(layout, scan_id)
        self.scan = load_scan(layout.scan_mesh(scan_id))
        self.points = self.scan.vertices
        mask = layout.hair_mask(scan_id)
        self.hair = np.load(mask) if mask.exists() else np.zeros(len(self.points), dtype=bool)
        self.lifted, units = read_lifted(layout, scan_id)
        self.mm_per_unit = MM_PER_UNIT[units]

    def to_raw(self, canonical: np.ndarray) -> np.ndarray:
        """(M, 3) canonical-frame points -> scanner frame, scan units."""
        return (canonical - self.transform.translation) @ self.transform.rotation / self.transform.scale

    def scan_to_surface_mm(self, vertices: np.ndarray, faces: np.ndarray, face_mask: np.ndarray) -> np.ndarray:
        """Distances (mm) of the scan's non-hair points whose closest triangle of the mesh
        (raw frame) has only ``face_mask`` vertices."""
        _, distance, triangle = closest_points(MeshRaycaster(vertices, faces), self.points[~self.hair])
        return distance[face_mask[faces[triangle]].all(axis=1)] * self.mm_per_unit

    def landmark_residual_mm(self, landmarks: np.ndarray) -> np.ndarray:
        """Distances (mm) of (68, 3) raw-frame model landmarks to the back-projected ones (used ids, where kept)."""
        used = LANDMARKS_USED[np.isfinite(self.lifted[LANDMARKS_USED]).all(axis=1)]
        return np.linalg.norm(landmarks[used] - self.lifted[used], axis=1) * self.mm_per_unit


def fitted_scans(layout: Layout, report: StageReport) -> list[ScanId]:
    """Every scan of every subject flame_fit fitted: those whose fitted mesh the subject's
    record names (not the folders on disk, which may hold a scan that has left the source)."""
    scans = []
    for record in report.records:
        if not record.ok:
            continue
        subject_dir = layout.subject_dir("flame_fit", SubjectId(record.item))
        written = {layout.root / path for path in record.outputs}
        expressions = sorted({path.parent.name for path in written if path.parent.parent == subject_dir})
        scans += [ScanId(record.item, e) for e in expressions if layout.flame_mesh(ScanId(record.item, e)) in written]
    return scans


def flame_distances(layout: Layout, model, scan_id: ScanId, frame: ScanFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One fitted scan: (scan-to-model distances, landmark residuals) in mm and the fitted
    vertices in the raw frame."""
    fitted = frame.to_raw(load_scan(layout.flame_mesh(scan_id)).vertices)
    face = model.vertex_regions == Region.FACE
    return frame.scan_to_surface_mm(fitted, model.faces, face), frame.landmark_residual_mm(model.landmarks(fitted)), fitted


def arap_distances(layout: Layout, topology, scan_id: ScanId, frame: ScanFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One refined scan: (scan-to-registration distances, each face vertex's distance to
    the scan) in mm and the registration's vertices in the raw frame."""
    registration = frame.to_raw(load_scan(layout.registration(scan_id)).vertices)
    _, off_scan, _ = closest_points(MeshRaycaster(frame.points, frame.scan.faces), registration[topology.face_mask])
    distances = frame.scan_to_surface_mm(registration, topology.faces, topology.face_mask)
    return distances, off_scan * frame.mm_per_unit, registration


def scan_quality(layout: Layout, scan_id: ScanId, subdivisions: int) -> dict[str, dict[str, float]]:
    """The figures from the scan alone for one scan, per registration stage that has it done
    (the same as in the stages' metrics, for ``tools.inspect_scan``)."""
    quality: dict[str, dict[str, float]] = {}
    if not layout.flame_mesh(scan_id).exists():
        return quality
    model = template_model(layout)
    frame = ScanFrame(layout, scan_id)
    to_model, residual, _ = flame_distances(layout, model, scan_id, frame)
    quality["flame_fit"] = {
        "scan_to_model_mm_median": percentile(to_model.tolist(), 50),
        "scan_to_model_mm_p95": percentile(to_model.tolist(), 95),
        "landmark_residual_mm_median": percentile(residual.tolist(), 50),
    }
    if layout.registration(scan_id).exists():
        distances, off_scan, _ = arap_distances(layout, registration_topology(model, subdivisions), scan_id, frame)
        quality["arap_refine"] = {
            "scan_to_registration_mm_median": percentile(distances.tolist(), 50),
            "scan_to_registration_mm_p95": percentile(distances.tolist(), 95),
            "face_beyond_1mm_share": float((off_scan > BEYOND_MM).mean()),
        }
    return quality


def flame_fit_metrics(layout: Layout, report: StageReport) -> dict:
    """Face-region quality of the fitted meshes, mm, over every fitted scan (``fitted_scans``).

    scan_to_model: scan points to the fitted surface (see the module docstring);
    landmark_residual: the fitted model's landmarks to the back-projected ones. With ground
    truth: correspondence, each fitted face vertex (away from true hair) to its true
    position; landmark_error, the fitted landmarks to the true ones; canonical rotation,
    translation and scale errors, the canonical frame the fit refined (see
    :mod:`nphm_core.scans.canonical`) against the scanner's pose, as rigid_align's are.
    """
    scan_to_model, residual, correspondence, landmark, pose = [], [], [], [], []
    model = template_model(layout) if report.ok_items else None
    face_vertices = model.vertex_regions == Region.FACE if model is not None else None
    scans = fitted_scans(layout, report)
    for scan_id in scans:
        frame = ScanFrame(layout, scan_id)
        to_model, residuals, fitted = flame_distances(layout, model, scan_id, frame)
        scan_to_model += to_model.tolist()
        residual += residuals.tolist()
        truth = read_truth(layout, scan_id)
        if truth is not None:
            face = face_vertices & ~truth["hair_mask"]
            correspondence += (np.linalg.norm(fitted[face] - truth["vertex_positions"][face], axis=1) * frame.mm_per_unit).tolist()
            landmark += (
                np.linalg.norm(model.landmarks(fitted)[LANDMARKS_USED] - truth["landmarks"][LANDMARKS_USED], axis=1)
                * frame.mm_per_unit
            ).tolist()
            centre = truth["landmarks"][LANDMARKS_USED].mean(axis=0)
            pose.append(rigid_errors(frame.transform.scale, frame.transform.rotation, frame.transform.translation, truth, centre))
    metrics = {
        "fitted_scans": len(scans),
        "scan_to_model_mm_median": percentile(scan_to_model, 50),
        "scan_to_model_mm_p95": percentile(scan_to_model, 95),
        "landmark_residual_mm_median": percentile(residual, 50),
    }
    if correspondence:
        metrics.update(
            landmark_error_mm_median=percentile(landmark, 50),
            correspondence_error_mm_median=percentile(correspondence, 50),
        )
        metrics.update({f"canonical_{name}_median": percentile(column, 50) for name, column in zip(RIGID_ERRORS, zip(*pose))})
    return {**metrics, "seconds_per_subject": report.seconds_per_item()}


def arap_refine_metrics(layout: Layout, report: StageReport, subdivisions: int) -> dict:
    """Face-region quality of the refined registrations, mm (see :func:`flame_fit_metrics`).

    scan_to_registration: scan points to the registration surface; face_beyond_1mm_share:
    the share of the registration's face vertices farther than 1 mm from the scan (where
    the scan has holes they lie over nothing, so a share of a few % is expected). With
    ground truth: correspondence, the model's own face vertices (the registration keeps
    them) to their true positions on the scan.
    """
    distances, correspondence, beyond = [], [], []
    if report.ok_items:
        model = template_model(layout)
        topology = registration_topology(model, subdivisions)
    for scan_id in ok_scans(report):
        frame = ScanFrame(layout, scan_id)
        to_registration, off_scan, registration = arap_distances(layout, topology, scan_id, frame)
        distances += to_registration.tolist()
        beyond.append(off_scan > BEYOND_MM)
        truth = read_truth(layout, scan_id)
        if truth is not None:
            coarse_face = (model.vertex_regions == Region.FACE) & ~truth["hair_mask"]
            correspondence += (
                np.linalg.norm(registration[: model.num_vertices][coarse_face] - truth["vertex_positions"][coarse_face], axis=1)
                * frame.mm_per_unit
            ).tolist()
    metrics = {
        "scan_to_registration_mm_median": percentile(distances, 50),
        "scan_to_registration_mm_p95": percentile(distances, 95),
        "face_beyond_1mm_share": float(np.concatenate(beyond).mean()) if beyond else None,
    }
    if correspondence:
        metrics["correspondence_error_mm_median"] = percentile(correspondence, 50)
    return {**metrics, "seconds_per_scan": report.seconds_per_item()}
