"""Midpoint (1-to-4) subdivision that carries per-vertex attributes along."""
from __future__ import annotations

import numpy as np


def midpoint_subdivide(faces: np.ndarray, attributes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle into four at its edge midpoints.

    The original vertices keep their ids; each unique edge adds one vertex whose
    attributes are the mean of the edge's two end points.

    Args:
        faces: (F, 3) int64 triangles.
        attributes: (V, C) float per-vertex values (positions, colours, ...).

    Returns:
        faces: (4F, 3) int64.
        attributes: (V + E, C), E the number of unique edges.
    """
    num_vertices = attributes.shape[0]
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1).astype(np.int64)
    # One int64 key per edge: a 1-D unique is much faster than a row-wise one.
    keys, edge_of = np.unique(edges[:, 0] * num_vertices + edges[:, 1], return_inverse=True)
    unique_edges = np.stack([keys // num_vertices, keys % num_vertices], axis=1)
    midpoint = (num_vertices + edge_of.reshape(3, -1)).T  # (F, 3): mid(01), mid(12), mid(20)
    a, b, c = faces.T
    ab, bc, ca = midpoint.T
    new_faces = np.concatenate(
        [np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1), np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)]
    )
    midpoints = 0.5 * (attributes[unique_edges[:, 0]] + attributes[unique_edges[:, 1]])
    return new_faces, np.concatenate([attributes, midpoints])
