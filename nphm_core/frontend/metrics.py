"""Metrics of the front-half stages: detection, back-projected landmarks, rigid alignment.

Every figure a scan's own data gives is there for every source; figures against ground
truth are added where the source has it (the simulated scanners), never in their place.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from nphm_core.frontend.alignment import align_landmarks
from nphm_core.frontend.config import RigidAlignParams
from nphm_core.frontend.steps import canonical_landmarks, read_lifted, read_transform
from nphm_core.geometry.angles import rotation_angle_deg
from nphm_core.geometry.similarity import umeyama
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT, MM_PER_UNIT, NPHM_UNITS_PER_METRE
from nphm_core.pipeline.layout import Layout
from nphm_core.pipeline.runner import SKIPPED, StageReport
from nphm_core.pipeline.stage_metrics import TRUTH_UNITS_MM, ok_scans, percentile, read_truth
from nphm_core.scans.morphable import LANDMARKS_USED, template_model


def landmark_metrics(report: StageReport) -> dict:
    """Detection rate (over the scans that reached the detector: ``skipped`` ones failed
    upstream), the detector's confidence, and how many faces needed a retried view
    (colourless, or another facing: see :mod:`nphm_core.frontend.landmarks.views`; the
    render of a scan without colours is grey but not a retry)."""
    scans = len(report.records)
    skipped = sum(record.status == SKIPPED for record in report.records)
    found = [record.values for record in report.records if record.ok]
    confidence = [values["confidence"] for values in found]
    views = Counter(f"{values['facing']} {'colour' if values['colours'] else 'grey'}" for values in found)
    return {
        "scans": scans,
        "skipped": skipped,
        "detected": len(found),
        "detection_rate": len(found) / (scans - skipped) if scans > skipped else None,
        "confidence_median": percentile(confidence, 50),
        "confidence_min": min(confidence, default=None),
        "retried_views": sum(bool(values["retried"]) for values in found),
        "views": dict(sorted(views.items())),
        "seconds_per_scan": report.seconds_per_item(),
    }


def backproject_metrics(layout: Layout, report: StageReport) -> dict:
    """Landmarks kept on the scan and why the others were dropped, the units chosen for each
    scan, how far the calibration moved them (median over scans of each scan's median, mm);
    where ground truth exists, the distance of the back-projected landmarks (48 used ids,
    where kept) to the true ones, mm, as detected and on the template's convention
    (``template_``: what the registration uses)."""
    found = [record.values for record in report.records if record.ok]
    dropped: Counter = Counter()
    for values in found:
        dropped.update(values["dropped"])
    metrics = {
        "landmarks_kept_median": percentile([values["used_valid"] for values in found], 50),
        "landmarks_used": len(LANDMARKS_USED),
        "dropped": dict(sorted(dropped.items())),
        "units": dict(sorted(Counter(values["units"] for values in found).items())),
    }
    shifts = [values["calibration_shift_mm_median"] for values in found if values.get("calibration_shift_mm_median") is not None]
    metrics["calibration_shift_mm_median"] = percentile(shifts, 50)
    conventions = {"": True, "template_": False}  # metric prefix -> read_lifted's ``detected``
    errors: dict[str, list[float]] = {prefix: [] for prefix in conventions}
    for scan_id in ok_scans(report):
        truth = read_truth(layout, scan_id)
        if truth is None:
            continue
        for prefix, detected in conventions.items():
            points, units = read_lifted(layout, scan_id, detected)
            used = LANDMARKS_USED[np.isfinite(points[LANDMARKS_USED]).all(axis=1)]
            distance = np.linalg.norm(points[used] * MM_PER_UNIT[units] - truth["landmarks"][used] * TRUTH_UNITS_MM, axis=1)
            errors[prefix].extend(distance.tolist())
    for prefix, values in errors.items():
        if values:
            metrics[f"{prefix}landmark_error_mm_median"] = percentile(values, 50)
            metrics[f"{prefix}landmark_error_mm_p95"] = percentile(values, 95)
    return {**metrics, "seconds_per_scan": report.seconds_per_item()}


RIGID_ERRORS = ("rotation_error_deg", "translation_error_mm", "scale_error_pct")
"""The names of :func:`rigid_errors`' figures, in its order."""


def rigid_errors(
    estimated_s: float, estimated_r: np.ndarray, estimated_t: np.ndarray, truth: dict, centre: np.ndarray
) -> tuple[float, float, float]:
    """Rotation (deg), translation (mm) and scale (%) error of a raw -> canonical similarity.

    Translation error is where the two transforms put the head centre (the true landmark
    centroid), so it does not depend on where the raw frame's origin happens to be.
    """
    angle = rotation_angle_deg(estimated_r @ truth["rotation"].T)
    moved = estimated_s * estimated_r @ centre + estimated_t
    true_moved = float(truth["scale"]) * truth["rotation"] @ centre + truth["translation"]
    translation_mm = np.linalg.norm(moved - true_moved) * MM_PER_CANONICAL_UNIT
    scale_pct = abs(estimated_s / float(truth["scale"]) - 1.0) * 100.0
    return float(angle), float(translation_mm), float(scale_pct)


def pose_rotations(
    truth: dict, estimated_r: np.ndarray, target: np.ndarray, mean_head: np.ndarray, params: RigidAlignParams
) -> tuple[float, float, float]:
    """Where a rigid rotation error comes from, against a simulated scan's truth (deg).

    ``target``: (68, 3) the template's mean-face landmarks and ``mean_head``: (V, 3) its
    mean head, canonical NPHM units.

    Returns:
        vs_ideal: the estimated rotation against the one the same fit gives on the true
            landmarks (what perfect detection and back-projection would give: the
            detector's and the lifting's share);
        ideal: that ideal fit against the scanner's pose (the share of the convention
            itself, mean-face landmarks, for this person's face);
        drawn_head: the whole drawn head (every template vertex) Procrustes-aligned onto
            the template's mean head, against the scanner's pose (how far the identity
            draw itself turns the head: no alignment of the surface can remove it).
    """
    ideal, _ = align_landmarks(truth["landmarks"], target, params, "true landmarks")
    head = umeyama(truth["vertex_positions"], mean_head)
    return (
        rotation_angle_deg(estimated_r @ ideal.transform.rotation.T),
        rotation_angle_deg(ideal.transform.rotation @ truth["rotation"].T),
        rotation_angle_deg(head.rotation @ truth["rotation"].T),
    )


def rigid_align_metrics(layout: Layout, report: StageReport, params: RigidAlignParams) -> dict:
    """The similarity's landmark residual (canonical frame, mm; median over scans of each
    scan's inlier median) and inlier count; where ground truth exists, the rotation,
    translation and scale errors of the similarity against the scanner's pose, and the
    rotation error split by :func:`pose_rotations`."""
    found = [record.values for record in report.records if record.ok]
    inliers = [values["inliers"] for values in found]
    metrics = {
        "residual_mm_median": percentile([values["residual_mm_median"] for values in found], 50),
        "residual_mm_worst_scan": max((values["residual_mm_median"] for values in found), default=None),
        "inliers_median": percentile(inliers, 50),
        "inliers_min": min(inliers, default=None),
    }
    errors = []
    scans = ok_scans(report)
    if scans:
        target, mean_head = canonical_landmarks(layout), NPHM_UNITS_PER_METRE * template_model(layout).v_template
    for scan_id in scans:
        truth = read_truth(layout, scan_id)
        if truth is None:
            continue
        transform = read_transform(layout, scan_id)
        centre = truth["landmarks"][LANDMARKS_USED].mean(axis=0)
        errors.append(
            rigid_errors(transform.scale, transform.rotation, transform.translation, truth, centre)
            + pose_rotations(truth, transform.rotation, target, mean_head, params)
        )
    if errors:
        names = (*RIGID_ERRORS, "rotation_vs_ideal_landmarks_deg", "ideal_landmarks_rotation_deg", "drawn_head_rotation_deg")
        metrics.update({f"{name}_median": percentile(column, 50) for name, column in zip(names, zip(*errors))})
    return {**metrics, "seconds_per_scan": report.seconds_per_item()}
