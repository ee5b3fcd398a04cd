"""A fit against a partial scan, over the scan's footprint."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from nphm_core.geometry.footprint import border_faces, compare_on_footprint


def _naive_border_faces(faces: np.ndarray) -> np.ndarray:
    count: dict[tuple[int, int], int] = {}
    for face in faces.tolist():
        for a, b in ((face[0], face[1]), (face[1], face[2]), (face[2], face[0])):
            key = (min(a, b), max(a, b))
            count[key] = count.get(key, 0) + 1
    border = {v for edge, n in count.items() if n == 1 for v in edge}
    return np.array([any(v in border for v in face) for face in faces.tolist()])


def _cap(sphere: trimesh.Trimesh, below: float) -> trimesh.Trimesh:
    """The part of ``sphere`` above z = ``below``: a partial scan with one border."""
    keep = sphere.vertices[sphere.faces].min(axis=1)[:, 2] > below
    cap = trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)
    cap.remove_unreferenced_vertices()
    return cap


def test_border_faces_match_a_naive_count_of_each_edges_triangles():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    cap = _cap(sphere, 0.3)
    assert not border_faces(sphere.faces).any()  # closed: no border
    expected = _naive_border_faces(cap.faces)
    assert expected.any() and (border_faces(cap.faces) == expected).all()


def test_a_closed_fit_on_a_partial_scan_counts_only_what_the_scan_covers():
    # a head-sized sphere (radius 90 mm, in metres) and a scan of its front half
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.09)
    scan = _cap(sphere, 0.0)
    rng = np.random.default_rng(0)
    exact = compare_on_footprint(sphere.vertices, sphere.faces, scan.vertices, scan.faces, 1000.0, 200_000, rng)
    assert exact["fscore_1mm"] > 0.98 and exact["normal_consistency"] > 0.99 and exact["chamfer_l1_mm"] < 0.4  # sample spacing alone
    assert 0.4 < exact["footprint_share"] < 0.5  # the back half is left out, and the band at the border
    # the same fit 2 mm too large: every distance ~2 mm, so no point within 1 mm
    grown = compare_on_footprint(sphere.vertices * 92 / 90, sphere.faces, scan.vertices, scan.faces, 1000.0, 200_000, rng)
    assert grown["fscore_1mm"] < 0.05 and grown["fscore_5mm"] > 0.98 and 1.8 < grown["chamfer_l1_mm"] < 2.2


def test_the_units_scale_the_distances():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=90.0)  # mm
    scan = _cap(sphere, 0.0)
    grown = compare_on_footprint(sphere.vertices * 92 / 90, sphere.faces, scan.vertices, scan.faces, 1.0, 200_000, np.random.default_rng(1))
    assert 1.8 < grown["chamfer_l1_mm"] < 2.2


def test_a_fit_that_misses_the_scan_entirely_is_an_error():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    scan = _cap(sphere, 0.9)  # a tiny cap: every triangle touches its border
    with pytest.raises(ValueError, match="no sample of the fit"):
        compare_on_footprint(sphere.vertices, sphere.faces, scan.vertices, scan.faces, 250.0, 1000, np.random.default_rng(0))
