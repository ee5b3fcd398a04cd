"""Metrics of the registration stages: the FLAME-format fit and the ARAP refinement."""

from __future__ import annotations

import numpy as np

from nphm_core.core.layout import Layout, ScanId, SubjectId
from nphm_core.core.morphable import LANDMARKS_USED, Region, template_model
from nphm_core.core.runner import StageReport
from nphm_core.core.scan_io import load_scan
from nphm_core.core.stage_metrics import ok_scans, percentile, read_truth
from nphm_core.frontend.steps import read_transform
from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.registration.arap_refine import registration_topology


def flame_fit_metrics(layout: Layout, report: StageReport) -> dict:
    """Face-region accuracy of the fitted meshes, mm, over every fitted scan.

    scan_to_model: scan points (not under true hair) whose closest model point lies on the
    model's face region, to the fitted surface. correspondence: each fitted face vertex to
    its true position on the scan. landmark: the fitted model's 48 used landmarks to the
    true ones. Distances in the raw frame (mm), through the inverse of rigid_align's
    transform, where the truth lives.
    """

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
        "scan_to_model_mm_median": percentile(scan_to_model, 50),
        "landmark_error_mm_median": percentile(landmark, 50),
        "correspondence_error_mm_median": percentile(correspondence, 50),
        "seconds_per_subject": report.seconds_per_item(),
    }


def arap_refine_metrics(layout: Layout, report: StageReport, subdivisions: int) -> dict:
    """Face-region accuracy of the refined registrations, mm (see :func:`flame_fit_metrics`).

    scan_to_registration: scan points whose closest registration triangle lies in the face
    region (away from true hair), to the registration surface; correspondence: the model's
    own face vertices (the registration keeps them) to their true positions on the scan.
    """

    distances, correspondence = [], []
    if report.ok_items:
        model = template_model(layout)
        topology = registration_topology(model, subdivisions)
    for scan_id in ok_scans(report):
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
        "scan_to_registration_mm_median": percentile(distances, 50),
        "scan_to_registration_mm_p95": percentile(distances, 95),
        "correspondence_error_mm_median": percentile(correspondence, 50),
        "seconds_per_scan": report.seconds_per_item(),
    }
