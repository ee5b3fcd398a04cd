"""One scan in 3D (``tools.inspect_scan <scan> --html``): the raw scan in its colours, its
landmarks (as detected, and moved onto the template's convention), the FLAME-format fit
and the registration, coloured by its distance to the scan with a mm colour bar.

Everything is shown in the scan's own frame and units (the fits are carried back from the
canonical frame), so the page shows the scan as it was captured. A layer whose stage has
not run for the scan is left out.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from nphm_core.frontend.steps import read_lifted
from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.registration.metrics import ScanFrame
from nphm_core.scans.previews import distance_colours
from nphm_core.scans.scan_io import load_scan
from nphm_core.scans.viewer import ColourBar, Layer, Panel, write_viewer

logger = logging.getLogger(__name__)

DISTANCE_RANGE_MM = 5.0
"""The registration's colours run from 0 (blue) to this distance to the scan (red), mm."""


def scan_panels(layout: Layout, scan_id: ScanId) -> tuple[list[Panel], ColourBar | None]:
    """The panel of one scan (see the module docstring) and the colour bar of its registration.

    Raises:
        FileNotFoundError: the scan was never acquired (its mesh is missing).
    """
    scan_path = layout.scan_mesh(scan_id)
    if not scan_path.exists():
        raise FileNotFoundError(f"{scan_path}: no acquired scan")
    if not layout.canonical_transform(scan_id).exists() or not layout.landmarks_3d(scan_id).exists():
        scan = load_scan(scan_path)
        return [Panel(str(scan_id), [Layer("scan", scan.vertices, scan.faces, scan.vertex_colors)])], None
    frame = ScanFrame(layout, scan_id)
    scan = frame.scan
    layers = [Layer("scan", scan.vertices, scan.faces, scan.vertex_colors)]
    detected, _ = read_lifted(layout, scan_id, detected=True)
    for name, points, colour in (
        ("landmarks detected", detected, "#ff2a2a"),
        ("landmarks on the template's convention", frame.lifted, "#1f6fff"),
    ):
        kept = points[np.isfinite(points).all(axis=1)]
        if len(kept):
            layers.append(Layer(name, kept, color=colour, point_size=7.0))
    if layout.flame_mesh(scan_id).exists():
        fit = load_scan(layout.flame_mesh(scan_id))
        layers.append(Layer("FLAME fit", frame.to_raw(fit.vertices), fit.faces, color="#d9b38c", visible=False))
    colour_bar = None
    if layout.registration(scan_id).exists():
        registration = load_scan(layout.registration(scan_id))
        vertices = frame.to_raw(registration.vertices)
        _, distance, _ = closest_points(MeshRaycaster(scan.vertices, scan.faces), vertices)
        distance_mm = distance * frame.mm_per_unit
        layers.append(
            Layer(
                "registration (distance to scan)",
                vertices,
                registration.faces,
                distance_colours(distance_mm, DISTANCE_RANGE_MM),
                visible=False,
            )
        )
        ramp = distance_colours(np.linspace(0.0, DISTANCE_RANGE_MM, 16), DISTANCE_RANGE_MM)
        colour_bar = ColourBar("registration: distance to the scan", 0.0, DISTANCE_RANGE_MM, "mm", ramp)
    return [Panel(str(scan_id), layers)], colour_bar


def write_scan_viewer(layout: Layout, scan_id: ScanId) -> Path:
    """Write the scan's page (:meth:`Layout.scan_viewer`); returns its path."""
    panels, colour_bar = scan_panels(layout, scan_id)
    return write_viewer(layout.scan_viewer(scan_id), f"{scan_id}: scan, landmarks, fits", panels, colour_bar)
