"""Pieces of a mesh: the scanned head and what lies around it (a floor, a chair, background).

Phone and multi-view-stereo scans often hold pieces of the room beside the head. They
widen the frame of every render until the face is a few pixels tall, and they take their
share of every sample of the scan. The pieces near the largest one (the head, or the bust
it sits on) are the subject: loose hair, ears cut off by a hole, a collar. Pieces wholly
outside the largest piece's bounding box, grown by half its diagonal, are clutter.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

GROWTH = 0.5
"""The largest piece's box is grown by this share of its diagonal on every side."""


def piece_labels(vertex_count: int, faces: np.ndarray) -> np.ndarray:
    """(N,) int connected-piece label of every vertex (shared vertices join faces)."""
    if len(faces) == 0:
        return np.arange(vertex_count)
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    graph = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(vertex_count, vertex_count))
    return connected_components(graph, directed=False)[1]


def subject_vertices(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Which vertices belong to the subject: the largest piece (most vertices on faces) and
    every piece that reaches into its box grown by :data:`GROWTH` of its diagonal.

    Args:
        vertices: (N, 3) positions, any frame and unit.
        faces: (F, 3) int triangles.

    Returns:
        (N,) bool; vertices on no face are False.
    """
    used = np.zeros(len(vertices), dtype=bool)
    used[np.asarray(faces).ravel()] = True
    if not used.any():
        return used
    labels = piece_labels(len(vertices), faces)
    counts = np.bincount(labels[used], minlength=labels.max() + 1)
    largest = vertices[used & (labels == counts.argmax())]
    low, high = largest.min(axis=0), largest.max(axis=0)
    margin = GROWTH * np.linalg.norm(high - low)
    inside = used & ((vertices >= low - margin) & (vertices <= high + margin)).all(axis=1)
    kept_pieces = np.unique(labels[inside])
    return used & np.isin(labels, kept_pieces)
