"""Scans in the pipeline's canonical NPHM frame, as every stage after the FLAME fit reads them.

``rigid_align`` places a scan by its landmarks (the paper's similarity onto the mean face's
landmarks). A face far from the mean turns that frame: its landmarks sit where the mean
face's would on a turned head. The FLAME fit refines the frame with the subject's identity
(a rotation and translation per scan, the scale kept), and writes the composed similarity
(:meth:`Layout.canonical_transform`). Only the similarity is stored; the scan is moved into
the frame when read, so no third copy of every scan lies on disk.
"""
from __future__ import annotations

import json

from nphm_core.geometry.similarity import Similarity
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.scans.scan_io import Scan, load_scan


def read_canonical_transform(layout: Layout, scan_id: ScanId) -> Similarity:
    """The similarity raw scan (scanner frame, scan units) -> canonical frame (NPHM units)."""
    return Similarity.from_json(json.loads(layout.canonical_transform(scan_id).read_text()))


def load_canonical_scan(layout: Layout, scan_id: ScanId) -> Scan:
    """The raw scan moved into the canonical frame (NPHM units; faces and colours kept)."""
    scan = load_scan(layout.scan_mesh(scan_id))
    vertices = read_canonical_transform(layout, scan_id).apply(scan.vertices)
    return Scan(vertices=vertices, faces=scan.faces, vertex_colors=scan.vertex_colors)
