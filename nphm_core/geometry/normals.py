"""Area-weighted vertex normals, vectorised for meshes of millions of faces."""
from __future__ import annotations

import numpy as np


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit normals: the sum of adjacent face normals weighted by face area.

    Args:
        vertices: (V, 3) float positions.
        faces: (F, 3) int triangles, counter-clockwise seen from outside.

    Returns:
        (V, 3) float64; vertices on no face get (0, 0, 0).
    """
    corners = vertices[faces]
    # The cross product's length is twice the area: area weighting comes for free.
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]).astype(np.float64)
    summed = np.zeros((len(vertices), 3))
    for axis in range(3):
        weights = np.repeat(face_normals[:, axis], 3)
        summed[:, axis] = np.bincount(faces.ravel(), weights=weights, minlength=len(vertices))
    length = np.linalg.norm(summed, axis=1, keepdims=True)
    return np.divide(summed, length, out=np.zeros_like(summed), where=length > 0)
