"""Angles that are defined for every input a float computation can give.

``arccos`` of a cosine computed in floats leaves its domain at the last bit (a trace of
3.0000000000000013 for an exact rotation gives NaN on one CPU and 0 on another) and
resolves only ~1e-6 deg near zero. Both functions here take ``atan2`` of the sine and
the cosine, which is exact near 0 and 180 deg and never NaN for finite input.
"""

from __future__ import annotations

import numpy as np


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """The angle (deg, in [0, 180]) of a (3, 3) rotation matrix, e.g. of ``found.T @ truth``."""
    rotation = np.asarray(rotation, dtype=np.float64)
    sine = 0.5 * np.linalg.norm([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    cosine = 0.5 * (np.trace(rotation) - 1.0)
    return float(np.degrees(np.arctan2(sine, cosine)))


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (deg, in [0, 180]) between (..., 3) vectors ``a`` and ``b`` (any lengths, not zero)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))
