"""A folder scan with interior geometry (a modelled head's teeth) comes in without it."""
from __future__ import annotations

import numpy as np
import trimesh

from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.scans.scan_io import load_scan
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
        values = FolderAcquisition(layout, tmp_path / "scans", folders, interior, "drop")(scan_id)
        acquired = load_scan(layout.scan_mesh(scan_id))
        assert len(acquired.vertices) == expected == values["vertices"]
        assert values["interior_vertices_dropped"] == len(head.vertices) - expected
        assert (np.linalg.norm(acquired.vertices, axis=1).min() > 99.0) == (interior == "drop")
        assert acquired.vertex_colors is not None


def test_loose_vertices_and_the_room_are_dropped_the_head_kept(tmp_path):
    """A scan as MeshLab leaves it after deleting the floor's faces, with a chair beside it."""
    head = trimesh.creation.icosphere(subdivisions=3, radius=100.0)
    chair = trimesh.creation.box(extents=(400.0, 400.0, 400.0))
    chair.apply_translation([1500.0, 0.0, 0.0])
    loose = np.random.default_rng(0).uniform(-3000.0, 3000.0, size=(500, 3))
    vertices = np.concatenate([head.vertices, loose, chair.vertices])
    faces = np.concatenate([head.faces, chair.faces + len(head.vertices) + len(loose)])
    folder = tmp_path / "scans" / "a" / "neutral_open"
    folder.mkdir(parents=True)
    trimesh.Trimesh(vertices, faces, process=False).export(folder / "scan.ply")
    _, _, folders = folder_scan_ids(tmp_path / "scans")
    layout = Layout(tmp_path / "project")
    values = FolderAcquisition(layout, tmp_path / "scans", folders, "drop", "drop")(ScanId("a", "neutral_open"))
    acquired = load_scan(layout.scan_mesh(ScanId("a", "neutral_open")))
    np.testing.assert_allclose(acquired.vertices, head.vertices)
    assert values["unreferenced_vertices_dropped"] == 500
    assert values["clutter_vertices_dropped"] == len(chair.vertices)
    assert values["interior_vertices_dropped"] == 0
    kept = FolderAcquisition(Layout(tmp_path / "kept"), tmp_path / "scans", folders, "keep", "keep")(ScanId("a", "neutral_open"))
    assert kept["vertices"] == len(head.vertices) + len(chair.vertices)  # loose vertices never stay
