"""A fitted surface against a partial scan, over the part of the head the scan covers.

A real scan is rarely a whole head: a face, a bust with an open neck, holes at the eyes
and mouth. A fit is a closed head, so comparing all of it with the scan counts the back of
the head and every hole as error. Here the fit is cut to the scan's *footprint*: a fit
sample counts when its closest point on the scan lies on a triangle away from the scan's
border (no vertex on an edge that only one triangle has). A fit sample beyond the scan's
edge or across one of its holes projects onto the border and is left out; one that is off
the surface inside the footprint stays, however far. The scan's own samples all count.
"""

from __future__ import annotations

import numpy as np

from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.geometry.surface_metrics import DEFAULT_THRESHOLDS_MM, compare_surfaces, restrict, sample_surface
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT


def border_faces(faces: np.ndarray) -> np.ndarray:
    """(F,) bool: the triangles with a vertex on the mesh's border.

    Args:
        faces: (F, 3) int vertex indices.

    Returns:
        True for each triangle with a vertex on an edge that no other triangle shares.
    """
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be an (F, 3) integer array, got {faces.dtype} {faces.shape}")
    vertex_count = int(faces.max(initial=-1)) + 1
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64), axis=1)
    # one int64 key per undirected edge: a 1-D unique, far faster than np.unique(axis=0)
    keys, counts = np.unique(edges[:, 0] * vertex_count + edges[:, 1], return_counts=True)
    lone = keys[counts == 1]
    on_border = np.zeros(vertex_count, dtype=bool)
    on_border[lone // vertex_count] = True
    on_border[lone % vertex_count] = True
    return on_border[faces].any(axis=1)


def compare_on_footprint(
    fit_vertices: np.ndarray,
    fit_faces: np.ndarray,
    scan_vertices: np.ndarray,
    scan_faces: np.ndarray,
    mm_per_unit: float,
    count: int,
    rng: np.random.Generator,
    thresholds_mm: tuple[float, ...] = DEFAULT_THRESHOLDS_MM,
) -> dict[str, float]:
    """:func:`~nphm_core.geometry.surface_metrics.compare_surfaces` of a fit against a
    scan, the fit cut to the scan's footprint (module docstring).

    Args:
        fit_vertices, fit_faces: (V, 3) float and (F, 3) int, the fitted mesh.
        scan_vertices, scan_faces: (W, 3) float and (G, 3) int, the scan, in the fit's frame.
        mm_per_unit: millimetres per unit of that frame (the scan's own units: 1000 for
            metres; 250 for the canonical NPHM frame).
        count: samples drawn on each surface before the cut.
        rng: draws them.
        thresholds_mm: F-score thresholds.

    Returns:
        ``compare_surfaces``' metrics in mm, with ``footprint_share``: the share of the
        fit's samples inside the footprint.

    Raises:
        ValueError: either mesh has no triangles, or no fit sample falls in the footprint.
    """
    if len(fit_faces) == 0 or len(scan_faces) == 0:
        raise ValueError("both the fit and the scan need triangles")
    if not (np.isfinite(mm_per_unit) and mm_per_unit > 0):
        raise ValueError(f"mm_per_unit must be positive and finite, got {mm_per_unit}")
    # compare_surfaces measures in NPHM units (x 250 = mm): bring both surfaces to that scale
    to_nphm = mm_per_unit / MM_PER_CANONICAL_UNIT
    fit = sample_surface(np.asarray(fit_vertices, dtype=np.float64) * to_nphm, fit_faces, count, rng)
    scan_vertices = np.asarray(scan_vertices, dtype=np.float64) * to_nphm
    scan = sample_surface(scan_vertices, scan_faces, count, rng)
    _, _, nearest_face = closest_points(MeshRaycaster(scan_vertices, np.asarray(scan_faces)), fit.points)
    inside = ~border_faces(scan_faces)[nearest_face]
    if not inside.any():
        raise ValueError("no sample of the fit lies over the scan's surface")
    metrics = compare_surfaces(restrict(fit, inside), scan, thresholds_mm)
    return {**metrics, "footprint_share": float(inside.mean())}
