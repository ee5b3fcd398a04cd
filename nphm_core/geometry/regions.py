"""Regions of the canonical frame that metrics are restricted to: the head above a torso
cut, and the face (points near the registration's face region)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT

TORSO_CUT_BELOW_CHIN = 0.1
"""The torso cut: a horizontal plane this far (NPHM units, 25 mm) below the face region."""

FACE_DISTANCE_MM = 10.0
"""The metrics' face region: points this close (mm) to the registration's face vertices."""


def region_masks(points: np.ndarray, registration: np.ndarray, face_mask: np.ndarray) -> dict[str, np.ndarray]:
    """{"head": (N,) bool, "face": (N,) bool} for (N, 3) points, canonical frame.

    Args:
        points: (N, 3) NPHM units.
        registration: (V, 3) the subject's registration (canonical frame).
        face_mask: (V,) bool, the registration topology's face region; a point within
            :data:`FACE_DISTANCE_MM` of its vertices is face.
    """
    face_vertices = registration[face_mask]
    cut = face_vertices[:, 1].min() - TORSO_CUT_BELOW_CHIN
    head = points[:, 1] > cut
    distance = cKDTree(face_vertices).query(points, workers=-1)[0] * MM_PER_CANONICAL_UNIT
    return {"head": head, "face": head & (distance < FACE_DISTANCE_MM)}
