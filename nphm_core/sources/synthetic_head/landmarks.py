"""The iBUG-68 landmark embedding of the procedural head (barycentric points on its faces)."""
from __future__ import annotations

import numpy as np

from nphm_core.scans.morphable import Region
from nphm_core.sources.synthetic_head.design import EYE_CENTRE, fissure_lids, slot_centre_and_gap
from nphm_core.sources.synthetic_head.surface import HeadParts

# iBUG-68 landmark embedding.

_LANDMARK_NUDGE = 0.0004
"""Lid, mouth-corner and inner-lip landmarks are kept this far (metres) onto the lid or
lip, so that their frontal rays hit the margin instead of slipping into the opening."""

# Frontal (x, y) design-frame targets of the inner landmarks, metres. They started on the
# modelled and painted features (brow arches, lid margins, vermilion borders, slot edges,
# nose bridge and base) and were then moved to where MediaPipe's face mesh, mapped to
# iBUG-68 as in NPHM-FACTS.md, puts them on renders of random identities (median over 80
# frontal renders, yaw within +-20 degrees, jaw 0 to 0.15 rad), made left/right symmetric.

_LEFT_BROW_LANDMARKS = np.array([
    [0.0158, 0.0325],
    [0.0301, 0.0354],
    [0.0433, 0.0376],
    [0.0535, 0.0358],
    [0.0597, 0.0303],
])
"""iBUG 22..26, inner to outer; MediaPipe puts them 1-3 mm above the painted brow."""

_NOSE_LANDMARKS = np.array([
    [0.0000, 0.0105],
    [0.0000, -0.0032],
    [0.0000, -0.0123],
    [0.0000, -0.0195],
    [-0.0119, -0.0295],
    [-0.0073, -0.0323],
    [0.0000, -0.0322],
    [0.0073, -0.0323],
    [0.0119, -0.0295],
])
"""iBUG 27..35: bridge from between the eyes to the tip, then the base right to left."""

_LEFT_EYE_LANDMARKS = np.array([
    [0.0186, 0.0078],
    [0.0291, 0.0142],
    [0.0392, 0.0145],
    [0.0457, 0.0112],
    [0.0380, 0.0064],
    [0.0282, 0.0061],
])
"""iBUG 42..47: inner corner, upper lid (two), outer corner, lower lid (two)."""

_OUTER_LIP_LANDMARKS = np.array([
    [-0.0242, -0.0529],
    [-0.0142, -0.0468],
    [-0.0071, -0.0448],
    [0.0000, -0.0453],
    [0.0071, -0.0448],
    [0.0142, -0.0468],
    [0.0242, -0.0529],
    [0.0188, -0.0569],
    [0.0075, -0.0612],
    [0.0000, -0.0615],
    [-0.0075, -0.0612],
    [-0.0188, -0.0569],
])
"""iBUG 48..59: right corner, upper border, left corner, lower border back to the right."""

_INNER_LIP_LANDMARKS = np.array([
    [-0.0224, -0.0526],
    [-0.0060, -0.0499],
    [0.0000, -0.0499],
    [0.0060, -0.0499],
    [0.0224, -0.0526],
    [0.0060, -0.0541],
    [0.0000, -0.0542],
    [-0.0060, -0.0541],
])
"""iBUG 60..67: inner corners on the slot's end walls, upper and lower slot edges."""


def _on_lid_margins(points):
    """Keep left-eye lid landmarks (iBUG 42..47 order) at least the nudge outside the
    opening, so their frontal rays hit the lid and not the eye socket."""
    local = points - EYE_CENTRE[:2]
    upper, lower = fissure_lids(local[:, 0])
    kept = points.copy()
    kept[1:3, 1] = np.maximum(points[1:3, 1], EYE_CENTRE[1] + upper[1:3] + _LANDMARK_NUDGE)
    kept[4:6, 1] = np.minimum(points[4:6, 1], EYE_CENTRE[1] + lower[4:6] - _LANDMARK_NUDGE)
    return kept


def _off_the_slot(points, above, below):
    """Move the points at indices ``above`` (``below``) at least the nudge above (below)
    the mouth slot, so that their frontal rays hit the lip."""
    centre_y, half_gap = slot_centre_and_gap(points[:, 0])
    kept = points.copy()
    kept[above, 1] = np.maximum(points[above, 1], centre_y[above] + half_gap[above] + _LANDMARK_NUDGE)
    kept[below, 1] = np.minimum(points[below, 1], centre_y[below] - half_gap[below] - _LANDMARK_NUDGE)
    return kept


def _inner_landmark_targets():
    """(51, 2) frontal (x, y) design-frame positions of iBUG 17..67."""
    mirror = np.array([-1.0, 1.0])
    left_eye = _on_lid_margins(_LEFT_EYE_LANDMARKS)
    right_eye = left_eye[[3, 2, 1, 0, 5, 4]] * mirror
    return np.concatenate([
        _LEFT_BROW_LANDMARKS[::-1] * mirror, _LEFT_BROW_LANDMARKS, _NOSE_LANDMARKS, right_eye, left_eye,
        _off_the_slot(_OUTER_LIP_LANDMARKS, [0, 6], []),
        _off_the_slot(_INNER_LIP_LANDMARKS, [1, 2, 3], [5, 6, 7]),
    ])


def _frontal_hits(vertices, faces, targets):
    """Front-most surface point under each (x, y) target, looking along -z.

    Args:
        vertices: (V, 3) float64; faces: (F, 3) int64; targets: (N, 2) float64, metres.

    Returns:
        (N,) int64 face ids and (N, 3) float64 barycentric coordinates.
    """
    corners = vertices[faces][:, :, :2]
    origin, edge1, edge2 = corners[:, 0], corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    det = edge1[:, 0] * edge2[:, 1] - edge1[:, 1] * edge2[:, 0]
    # Triangles seen edge-on can not be hit.
    valid = np.abs(det) > 1e-14
    safe_det = np.where(valid, det, 1.0)
    face_ids, bary = np.zeros(len(targets), dtype=np.int64), np.zeros((len(targets), 3))
    for index, target in enumerate(targets):
        offset = target - origin
        u = np.where(valid, (offset[:, 0] * edge2[:, 1] - offset[:, 1] * edge2[:, 0]) / safe_det, -1.0)
        v = np.where(valid, (edge1[:, 0] * offset[:, 1] - edge1[:, 1] * offset[:, 0]) / safe_det, -1.0)
        inside = np.flatnonzero((u >= 0) & (v >= 0) & (u + v <= 1))
        weights = np.stack([1.0 - u[inside] - v[inside], u[inside], v[inside]], axis=1)
        depth = np.einsum("ni,ni->n", weights, vertices[faces[inside]][:, :, 2])
        best = np.argmax(depth)
        face_ids[index], bary[index] = inside[best], weights[best]
    return face_ids, bary


def _contour_vertices(vertices, regions, parts):
    """(17,) head vertex ids on the frontal silhouette of the cheeks and jaw (iBUG 0..16),
    from the subject's right, at eye level, round the chin to the left."""
    head = vertices[parts.head]
    candidates = np.flatnonzero((regions[parts.head] == Region.FACE) & (head[:, 2] > 0.0))
    offset = head[candidates, :2] - np.array([0.0, EYE_CENTRE[1] - 0.002])
    angle = np.arctan2(offset[:, 1], offset[:, 0]) % (2.0 * np.pi)
    radius = np.linalg.norm(offset, axis=1)
    wanted = np.pi + np.arange(17) * np.pi / 16.0
    wanted[0], wanted[-1] = np.pi - 0.02, 2.0 * np.pi + 0.02
    difference = np.abs((angle[None, :] - wanted[:, None] + np.pi) % (2.0 * np.pi) - np.pi)
    score = np.where(difference < np.radians(3.0), radius[None, :], -np.inf)
    return candidates[np.argmax(score, axis=1)]


def landmark_embedding(vertices: np.ndarray, faces: np.ndarray, regions: np.ndarray, parts: HeadParts) -> tuple[np.ndarray, np.ndarray]:
    """iBUG-68 embedding on the head surface: (68,) int64 face ids, (68, 3) float64
    barycentric coordinates."""
    head_faces = np.flatnonzero(faces.max(axis=1) < parts.head.stop)
    inner_faces, inner_bary = _frontal_hits(vertices, faces[head_faces], _inner_landmark_targets())
    contour = _contour_vertices(vertices, regions, parts)
    # Each contour landmark is a vertex: barycentric (1, 0, 0) up to order in a face using it.
    contour_faces = np.argmax(np.any(faces[head_faces][None, :, :] == contour[:, None, None], axis=2), axis=1)
    contour_bary = (faces[head_faces[contour_faces]] == contour[:, None]).astype(np.float64)
    face_ids = np.concatenate([head_faces[contour_faces], head_faces[inner_faces]])
    return face_ids, np.concatenate([contour_bary, inner_bary])


