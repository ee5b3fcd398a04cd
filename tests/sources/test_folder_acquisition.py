"""A folder scan with interior geometry (a modelled head's teeth) comes in without it."""
from __future__ import annotations

import numpy as np
import trimesh

from nphm_core.core.layout import Layout, ScanId
from nphm_core.core.scan_io import load_scan
from nphm_core.sources.acquire import FolderAcquisition, folder_scan_ids


def test_interior_geometry_is_dropped_unless_kept(tmp_path):
    outer = trimesh.creation.icosphere(subdivisions=3, radius=100.0)
    inner = trimesh.creation.icosphere(subdivisions=2, radius=30.0)
    head = trimesh.util.concatenate([outer, inner])
    head.visual.vertex_colors = np.tile([200, 150, 120, 255], (len(head.vertices), 1)).astype(np.uint8)
    folder = tmp_path / "scans" / "a" / "neutral_open"
    folder.mkdir(parents=True)
    head.export(folder / "scan.ply")
    _, _, folders = folder_scan_ids(tmp_path / "scans")
    scan_id = ScanId("a", "neutral_open")
    for interior, expected in (("drop", len(outer.vertices)), ("keep", len(head.vertices))):
        layout = Layout(tmp_path / interior)
        values = FolderAcquisition(layout, tmp_path / "scans", folders, interior)(scan_id)
        acquired = load_scan(layout.scan_mesh(scan_id))
        assert len(acquired.vertices) == expected == values["vertices"]
        assert values["interior_vertices_dropped"] == len(head.vertices) - expected
        assert (np.linalg.norm(acquired.vertices, axis=1).min() > 99.0) == (interior == "drop")
        assert acquired.vertex_colors is not None
