"""Stage metrics; the only module that reads the simulated scanner's ground truth.

Every stage writes ``metrics/<stage>.json`` with a fixed set of keys. Accuracy keys are
``null`` when there is no ground truth (a user's own scans).
"""

from __future__ import annotations

import numpy as np

from nphm_core.frontend import read_lifted, read_transform
from nphm_core.layout import Layout, ScanId, SubjectId
from nphm_core.morphable import LANDMARKS_USED, MM_PER_CANONICAL_UNIT
from nphm_core.runner import StageReport

TRUTH_UNITS_MM = 1.0
"""The simulated scanner writes scans and truth in millimetres."""


def read_truth(layout: Layout, scan_id: ScanId) -> dict[str, np.ndarray] | None:
    path = layout.ground_truth(scan_id)
    if not path.exists():
        return None
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def _stat(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _ok_scans(report: StageReport) -> list[ScanId]:
    return [ScanId.parse(item) for item in report.ok_items]


def basic_metrics(report: StageReport) -> dict:
    return {"scans": len(report.records), "seconds_per_scan": report.seconds_per_item()}


def landmark_metrics(report: StageReport) -> dict:
    scans = len(report.records)
    detected = len(report.ok_items)
    return {
        "scans": scans,
        "detected": detected,
        "detection_rate": detected / scans if scans else None,
        "seconds_per_scan": report.seconds_per_item(),
    }


def backproject_metrics(layout: Layout, report: StageReport) -> dict:
    """Distance of back-projected landmarks (48 used ids, where kept) to the true ones, mm."""
    errors: list[float] = []
    for scan_id in _ok_scans(report):
        truth = read_truth(layout, scan_id)
        if truth is None:
            continue
        points, units = read_lifted(layout, scan_id)
        used = LANDMARKS_USED[np.isfinite(points[LANDMARKS_USED]).all(axis=1)]
        distance = np.linalg.norm(points[used] - truth["landmarks"][used], axis=1) * TRUTH_UNITS_MM
        errors.extend(distance.tolist())
    return {
        "landmark_error_mm_median": _stat(errors, 50),
        "landmark_error_mm_p95": _stat(errors, 95),
        "seconds_per_scan": report.seconds_per_item(),
    }


def rigid_errors(
    estimated_s: float, estimated_r: np.ndarray, estimated_t: np.ndarray, truth: dict, centre: np.ndarray
) -> tuple[float, float, float]:
    """Rotation (deg), translation (mm) and scale (%) error of a raw -> canonical similarity.

    Translation error is where the two transforms put the head centre (the true landmark
    centroid), so it does not depend on where the raw frame's origin happens to be.
    """
    relative = estimated_r @ truth["rotation"].T
    angle = np.degrees(np.arccos(np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0)))
    moved = estimated_s * estimated_r @ centre + estimated_t
    true_moved = float(truth["scale"]) * truth["rotation"] @ centre + truth["translation"]
    translation_mm = np.linalg.norm(moved - true_moved) * MM_PER_CANONICAL_UNIT
    scale_pct = abs(estimated_s / float(truth["scale"]) - 1.0) * 100.0
    return float(angle), float(translation_mm), float(scale_pct)


def rigid_align_metrics(layout: Layout, report: StageReport) -> dict:
    rotation, translation, scale = [], [], []
    for scan_id in _ok_scans(report):
        truth = read_truth(layout, scan_id)
        if truth is None:
            continue
        transform = read_transform(layout, scan_id)
        centre = truth["landmarks"][LANDMARKS_USED].mean(axis=0)
        errors = rigid_errors(transform.scale, transform.rotation, transform.translation, truth, centre)
        rotation.append(errors[0])
        translation.append(errors[1])
        scale.append(errors[2])
    return {
        "rotation_error_deg_median": _stat(rotation, 50),
        "translation_error_mm_median": _stat(translation, 50),
        "scale_error_pct_median": _stat(scale, 50),
        "seconds_per_scan": report.seconds_per_item(),
    }


def flame_fit_metrics(layout: Layout, report: StageReport) -> dict:
    """Face-region accuracy of the fitted meshes, mm, over every fitted scan.

    scan_to_model: scan points (not under true hair) whose closest model point lies on the
    model's face region, to the fitted surface. correspondence: each fitted face vertex to
    its true position on the scan. landmark: the fitted model's 48 used landmarks to the
    true ones. Distances in the raw frame (mm), through the inverse of rigid_align's
    transform, where the truth lives.
    """
    from nphm_core.flame_fit import template_model
    from nphm_core.geometry.raycast import MeshRaycaster, closest_points
    from nphm_core.morphable import Region
    from nphm_core.scan_io import load_scan

    scan_to_model, correspondence, landmark = [], [], []
    model = template_model(layout) if report.ok_items else None
    for subject in report.ok_items:
        for scan_id in (
            ScanId(subject, p.name)
            for p in sorted(layout.subject_dir("flame_fit", SubjectId(subject)).iterdir())
            if p.is_dir()
        ):
            truth = read_truth(layout, scan_id)
            if truth is None:
                continue
            transform = read_transform(layout, scan_id)
            to_raw = lambda points: (points - transform.translation) @ transform.rotation / transform.scale  # noqa: E731
            fitted = to_raw(load_scan(layout.flame_mesh(scan_id)).vertices)
            face = (model.vertex_regions == Region.FACE) & ~truth["hair_mask"]
            correspondence += np.linalg.norm(fitted[face] - truth["vertex_positions"][face], axis=1).tolist()
            landmark += np.linalg.norm(
                model.landmarks(fitted)[LANDMARKS_USED] - truth["landmarks"][LANDMARKS_USED], axis=1
            ).tolist()
            scan_points = load_scan(layout.scan_mesh(scan_id)).vertices
            _, distance, triangle = closest_points(MeshRaycaster(fitted, model.faces), scan_points)
            on_face = face[model.faces[triangle]].all(axis=1)
            scan_to_model += distance[on_face].tolist()
    return {
        "scan_to_model_mm_median": _stat(scan_to_model, 50),
        "landmark_error_mm_median": _stat(landmark, 50),
        "correspondence_error_mm_median": _stat(correspondence, 50),
        "seconds_per_subject": report.seconds_per_item(),
    }


def arap_refine_metrics(layout: Layout, report: StageReport, subdivisions: int) -> dict:
    """Face-region accuracy of the refined registrations, mm (see :func:`flame_fit_metrics`).

    scan_to_registration: scan points whose closest registration triangle lies in the face
    region (away from true hair), to the registration surface; correspondence: the model's
    own face vertices (the registration keeps them) to their true positions on the scan.
    """
    from nphm_core.arap_refine import registration_topology
    from nphm_core.flame_fit import template_model
    from nphm_core.geometry.raycast import MeshRaycaster, closest_points
    from nphm_core.morphable import Region
    from nphm_core.scan_io import load_scan

    distances, correspondence = [], []
    if report.ok_items:
        model = template_model(layout)
        topology = registration_topology(model, subdivisions)
    for scan_id in _ok_scans(report):
        truth = read_truth(layout, scan_id)
        if truth is None:
            continue
        transform = read_transform(layout, scan_id)
        registration = (
            (load_scan(layout.registration(scan_id)).vertices - transform.translation)
            @ transform.rotation
            / transform.scale
        )
        coarse_face = (model.vertex_regions == Region.FACE) & ~truth["hair_mask"]
        correspondence += np.linalg.norm(
            registration[: model.num_vertices][coarse_face] - truth["vertex_positions"][coarse_face], axis=1
        ).tolist()
        usable = topology.face_mask.copy()
        usable[: model.num_vertices] &= ~truth["hair_mask"]
        _, distance, triangle = closest_points(
            MeshRaycaster(registration, topology.faces), load_scan(layout.scan_mesh(scan_id)).vertices
        )
        distances += distance[usable[topology.faces[triangle]].all(axis=1)].tolist()
    return {
        "scan_to_registration_mm_median": _stat(distances, 50),
        "scan_to_registration_mm_p95": _stat(distances, 95),
        "correspondence_error_mm_median": _stat(correspondence, 50),
        "seconds_per_scan": report.seconds_per_item(),
    }


def sample_sdf_metrics(report: StageReport) -> dict:
    ok = [record for record in report.records if record.ok]
    return {
        "subjects": len(report.records),
        "sampled": len(ok),
        "face_share": sum(record.values["face_share"] for record in ok) / len(ok) if ok else None,
        "seconds_per_subject": report.seconds_per_item(),
    }


EVALUATION_KEYS = ("chamfer_l1_mm", "normal_consistency", "fscore_1.5mm", "fscore_1mm", "fscore_5mm", "seconds_per_fit")


def evaluation_rows(report: StageReport, canonical_expression: str) -> dict[str, dict[str, list[dict]]]:
    """{"identity" | "expression": {method: [per-scan result dicts]}} from the evaluate
    report; failed fits are kept (they carry ``error``)."""
    rows: dict[str, dict[str, list[dict]]] = {"identity": {}, "expression": {}}
    for record in report.records:
        if not record.ok:
            continue
        for scan, by_method in record.values["scans"].items():
            task = "identity" if ScanId.parse(scan).expression == canonical_expression else "expression"
            for method, result in by_method.items():
                rows[task].setdefault(method, []).append({"scan": scan, **result})
    return rows


def evaluate_metrics(report: StageReport, canonical_expression: str, methods: list[str]) -> dict:
    """``metrics/evaluate.json``: per task and method, the mean over held-out scans of the
    face-region figures, and under ``head`` the same for the whole head; a method with no
    successful fit in a task has None values."""
    rows = evaluation_rows(report, canonical_expression)

    def mean(task: str, method: str, region: str) -> dict:
        fitted = [row for row in rows[task].get(method, []) if "error" not in row]
        values = {}
        for key in EVALUATION_KEYS:
            numbers = [row["seconds_per_fit"] if key == "seconds_per_fit" else row[region][key] for row in fitted]
            values[key] = float(np.mean(numbers)) if numbers else None
        return values

    out = {task: {method: mean(task, method, "face") for method in methods} for task in ("identity", "expression")}
    out["head"] = {
        task: {method: mean(task, method, "head") for method in methods} for task in ("identity", "expression")
    }
    return out
