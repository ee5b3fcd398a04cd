"""One held-out scan in 3D (``data/evaluate/<subject>/<expression>/view.html``): the depth
points every method saw, each method's reconstruction with its face Chamfer in the panel's
title, and the scan, side by side under one camera, in the evaluation figure's order."""

from __future__ import annotations

import numpy as np

from nphm_core.evaluation.report import NAMES, ORDER
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.scans.scan_io import Scan
from nphm_core.scans.viewer import Layer, Panel, decimated, write_viewer

PAGE_FACES = 50_000
"""Triangles each mesh keeps on the page (eight panels of a page stay a few MB)."""


def scan_layer(scan: Scan) -> Layer:
    """The scan as the page shows it: in its colours, decimated to :data:`PAGE_FACES`
    (kept in memory while the methods fit, instead of the whole scan or a second read)."""
    return decimated(Layer("scan", scan.vertices, scan.faces, scan.vertex_colors), PAGE_FACES)


def write_scan_page(
    layout: Layout,
    scan_id: ScanId,
    points: np.ndarray,
    scan: Layer,
    meshes: dict[str, tuple[np.ndarray, np.ndarray]],
    results: dict[str, dict],
) -> None:
    """Write the page of one held-out scan.

    Args:
        points: (N, 3) the depth points fitted, canonical frame, NPHM units.
        scan: the aligned scan, canonical frame (:func:`scan_layer`).
        meshes: method -> ((V, 3) vertices, (F, 3) faces) of its reconstruction.
        results: method -> its figures (``{"face": {"chamfer_l1_mm": ...}, "head": ...}``) or ``{"error": ...}``.
    """
    panels = [Panel("input points", [Layer("input points", points, color="#e6782a", point_size=3.0)])]
    for method in [m for m in ORDER if m in meshes]:
        vertices, faces = meshes[method]
        chamfer = results.get(method, {}).get("face", {}).get("chamfer_l1_mm")
        title = NAMES[method] + ("" if chamfer is None else f": {chamfer:.2f} mm")
        panels.append(Panel(title, [Layer("reconstructions", vertices, faces)]))
    panels.append(Panel("scan", [scan]))
    write_viewer(
        layout.evaluation_viewer(scan_id),
        f"{scan_id}: every method's fit to one depth map (face L1-Chamfer in mm)",
        panels,
        max_faces=PAGE_FACES,
    )
