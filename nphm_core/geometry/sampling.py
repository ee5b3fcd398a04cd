"""Area-weighted random points on triangle meshes, as (face id, barycentric) pairs."""

from __future__ import annotations

import numpy as np


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) float64 areas of (F, 3) int triangles over (V, 3) vertices."""
    corners = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)


def sample_barycentric(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator, face_mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Points uniform by area on the mesh (optionally only on faces where ``face_mask``).

    Returns:
        face_ids: (count,) int64 triangle of each point.
        bary: (count, 3) float64 barycentric coordinates (non-negative, rows sum to one).

    Raises:
        ValueError: the selected faces have no area.
    """
    areas = triangle_areas(vertices, faces)
    if face_mask is not None:
        areas = np.where(face_mask, areas, 0.0)
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError("no triangle with positive area to sample from")
    face_ids = rng.choice(len(faces), size=count, p=areas / total)
    u, v = rng.random((2, count))
    flip = u + v > 1.0  # fold the unit square onto the triangle
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    return face_ids.astype(np.int64), np.stack([1.0 - u - v, u, v], axis=1)
