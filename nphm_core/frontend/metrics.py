"""Metrics of the front-half stages: detection, back-projected landmarks, rigid alignment."""

from __future__ import annotations

import numpy as np

from nphm_core.core.layout import Layout
from nphm_core.core.morphable import LANDMARKS_USED
from nphm_core.core.runner import StageReport
from nphm_core.core.stage_metrics import TRUTH_UNITS_MM, ok_scans, percentile, read_truth
from nphm_core.frontend.steps import read_lifted, read_transform
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT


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
    for scan_id in ok_scans(report):
        truth = read_truth(layout, scan_id)
        if truth is None:
            continue
        points, units = read_lifted(layout, scan_id)
        used = LANDMARKS_USED[np.isfinite(points[LANDMARKS_USED]).all(axis=1)]
        distance = np.linalg.norm(points[used] - truth["landmarks"][used], axis=1) * TRUTH_UNITS_MM
        errors.extend(distance.tolist())
    return {
        "landmark_error_mm_median": percentile(errors, 50),
        "landmark_error_mm_p95": percentile(errors, 95),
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
    for scan_id in ok_scans(report):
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
        "rotation_error_deg_median": percentile(rotation, 50),
        "translation_error_mm_median": percentile(translation, 50),
        "scale_error_pct_median": percentile(scale, 50),
        "seconds_per_scan": report.seconds_per_item(),
    }
