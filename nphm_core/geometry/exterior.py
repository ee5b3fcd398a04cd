"""The outer surface of a mesh: the vertices a scanner could see from outside.

Meshes made by modelling tools and rigs (ICT-FaceKit, FLAME exports with eyeballs, game
heads) hold interior geometry: teeth, tongue, mouth and eye sockets, eyeballs behind the
lids. A range scan never has it, and a registration of the head's outer surface cannot
reach it, so it must stay out of the data terms and of the scan-to-registration figures.
A vertex is exterior when a ray from it escapes the mesh along at least one of a fixed set
of directions spread over the sphere.
"""
from __future__ import annotations

import numpy as np

from nphm_core.geometry.raycast import MeshRaycaster

EXTERIOR_DIRECTIONS = 128
"""Ray directions tried per vertex (~18 deg apart): a narrow fold of the ear or the nostril
still finds one."""

ORIGIN_OFFSET = 1e-4
"""Rays start this share of the mesh's bounding-box diagonal off the vertex, so the
vertex's own triangles do not stop them."""


def sphere_directions(count: int) -> np.ndarray:
    """(count, 3) float64 unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    index = np.arange(count) + 0.5
    z = 1.0 - 2.0 * index / count
    azimuth = np.pi * (1.0 + 5.0**0.5) * index
    radius = np.sqrt(1.0 - z**2)
    return np.stack([radius * np.cos(azimuth), radius * np.sin(azimuth), z], axis=1)


def exterior_vertices(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray | None = None,
    directions: int = EXTERIOR_DIRECTIONS,
) -> np.ndarray:
    """Which vertices see out of the mesh along at least one direction.

    Args:
        vertices: (N, 3) positions, any frame and unit.
        faces: (F, 3) int triangles.
        normals: optional (N, 3) unit outward normals, tried first (most outer vertices
            escape along their normal, so only the rest are cast along the sphere).
        directions: how many directions of :func:`sphere_directions` to try.

    Returns:
        (N,) bool; vertices on no triangle count as exterior (nothing can hide them).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    exterior = np.ones(len(vertices), dtype=bool)
    if len(faces) == 0 or len(vertices) == 0:
        return exterior
    used = np.zeros(len(vertices), dtype=bool)
    used[np.asarray(faces).ravel()] = True
    exterior[used] = False
    raycaster = MeshRaycaster(vertices, faces)
    offset = ORIGIN_OFFSET * float(np.linalg.norm(np.ptp(vertices[used], axis=0)))
    candidates = [] if normals is None else [np.asarray(normals, dtype=np.float64)]
    candidates += list(sphere_directions(directions))
    for direction in candidates:
        remaining = np.flatnonzero(~exterior)
        if direction.ndim == 2:
            remaining = remaining[np.linalg.norm(direction[remaining], axis=1) > 0.5]
            ray = direction[remaining]
        else:
            ray = np.broadcast_to(direction, (remaining.size, 3))
        if remaining.size == 0:
            continue
        escaped = ~raycaster.cast(vertices[remaining] + offset * ray, ray).hit
        exterior[remaining[escaped]] = True
    return exterior
