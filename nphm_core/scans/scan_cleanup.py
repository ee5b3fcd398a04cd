"""A scan less what no scanner of the head would give (the folder source's ``acquire`` and
the model's API fitting a user's mesh both take it off)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from nphm_core.geometry.components import subject_vertices
from nphm_core.geometry.exterior import exterior_vertices
from nphm_core.geometry.normals import vertex_normals
from nphm_core.pipeline.errors import ScanError
from nphm_core.scans.scan_io import Scan, submesh


def clean_scan(scan: Scan, interior: str, clutter: str, source: Path | str) -> tuple[Scan, dict[str, int]]:
    """A user's scan less what no scanner of the head would give: vertices on no face
    (left by editing tools; they would widen every render's frame), pieces away from the
    head (``clutter: drop``, see :mod:`nphm_core.geometry.components`) and geometry no ray
    from outside reaches (``interior: drop``, see :mod:`nphm_core.geometry.exterior`).

    Returns:
        The cleaned scan and how many vertices each step dropped.

    Raises:
        ScanError: nothing is left.
    """
    loaded = len(scan.vertices)
    scan = submesh(scan, np.ones(loaded, dtype=bool))
    dropped = {"unreferenced_vertices_dropped": loaded - len(scan.vertices)}
    steps = {
        "clutter": (clutter, lambda: subject_vertices(scan.vertices, scan.faces)),
        "interior": (interior, lambda: exterior_vertices(scan.vertices, scan.faces, vertex_normals(scan.vertices, scan.faces))),
    }
    for name, (choice, keep) in steps.items():
        before = len(scan.vertices)
        if choice == "drop":
            scan = submesh(scan, keep())
        dropped[f"{name}_vertices_dropped"] = before - len(scan.vertices)
    if len(scan.faces) == 0:
        raise ScanError(f"{source}: no surface is left once loose vertices, clutter and interior are dropped (data.clutter, data.interior: keep)")
    return scan, dropped
