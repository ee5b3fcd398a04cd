"""Design constants of the procedural head and small geometric helpers.

Frame and units: the design frame, FLAME axes and metres, origin midway between the ear
canals; paired features are given for the subject's left (+x)."""
from __future__ import annotations

import numpy as np

# Small geometric helpers. Points are (N, 3) float64 arrays in metres.


def row_norm(vectors: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->i", vectors, vectors))


def smoothstep(t: np.ndarray | float) -> np.ndarray:
    """Cubic step: 0 for t <= 0, 1 for t >= 1, smooth between."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def sigmoid(t: np.ndarray | float) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * t))


def rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


MIRROR = np.array([-1.0, 1.0, 1.0])
"""Multiply by this to mirror a point or vector across the symmetry plane x = 0."""


def mirror_x(points: np.ndarray) -> np.ndarray:
    """Fold space about the symmetry plane, so one left-side primitive makes a pair."""
    folded = points.copy()
    folded[:, 0] = np.abs(folded[:, 0])
    return folded


# Head layout in the design frame: FLAME axes and metres, origin midway between the ear
# canals. The built model is moved to its vertex centroid (in y and z) at the end. Paired
# features are given for the subject's left (+x).

EYE_CENTRE = np.array([0.031875, 0.010, 0.0685])
"""Centre of the left lid shell and of the eye socket."""
EYE_RADIUS = 0.0120
LID_GAP = 0.0006
LID_RADIUS = EYE_RADIUS + 0.0024
EYEBALL_CENTRE = EYE_CENTRE + np.array([0.0, 0.0, 0.0013])
"""The eyeball sits a little forward in its lid shell (the excess is hidden inside the
lids) so that the eye seen through the opening is close to the lid margin in depth."""
FISSURE_HALF_WIDTH = 0.0135
_FISSURE_UPPER = 0.0047
_FISSURE_LOWER = 0.0036
_CANTHAL_TILT = 0.0012
"""Lid opening: half width, upper and lower heights at the middle, outer-corner rise."""

STOMION = np.array([0.0, -0.052, 0.0995])
MOUTH_HALF_WIDTH = 0.0240
_MOUTH_HALF_GAP = 0.0015
"""Half height of the mouth slot in the middle at rest (it closes towards the corners)."""
ARCH_RADIUS = 0.036
"""Radius (top view) of the dental arch that the lips and the slot follow."""
SLOT_BACK_Z = 0.072
MOUTH_INTERIOR_DEPTH = 0.001
"""Slot walls behind (arch-straightened) z = stomion z + this, about 6 mm behind the lip
fronts, are mouth interior; the walls in front of it are the inner lips."""
CAVITY_CENTRE = np.array([0.0, STOMION[1] - 0.004, 0.058])
CAVITY_RADII = np.array([0.021, 0.011, 0.020])

NOSTRIL_CENTRE = np.array([0.0066, -0.0282, 0.1040])
NOSTRIL_RADII = np.array([0.0032, 0.0022, 0.0055])
NOSTRIL_ROTATION = rotation_y(0.35)

EAR_CENTRE = np.array([0.077, 0.001, -0.021])
EAR_FRAME = rotation_y(np.radians(28.0)) @ rotation_x(np.radians(-12.0))
"""Left ear flap: flared 28 degrees out at the back, tilted 12 degrees back."""

NECK_BOTTOM_Y = -0.170


def bend_to_arch(points: np.ndarray, centre: np.ndarray = STOMION, radius: float = ARCH_RADIUS) -> np.ndarray:
    """Straighten the dental arch: points on a circle of ``radius`` (top view) through
    ``centre`` map to the plane z = centre z, so straight lip primitives follow the arch."""
    bent = points.copy()
    bent[:, 2] = bent[:, 2] + (bent[:, 0] - centre[0]) ** 2 / (2.0 * radius)
    return bent


def fissure_lids(lateral: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eyelid margins of the left eye in frontal projection.

    Args:
        lateral: (N,) x offset from the eye centre, metres (+ towards the outer corner).

    Returns:
        upper, lower: (N,) y offsets of the upper and lower lid margins from the eye centre.
    """
    t = np.clip(lateral / FISSURE_HALF_WIDTH, -1.0, 1.0)
    bulge = 1.0 - t * t
    mid = _CANTHAL_TILT * t
    return mid + _FISSURE_UPPER * bulge * (1.0 - 0.15 * t), mid - _FISSURE_LOWER * bulge * (1.0 + 0.2 * t)


def slot_centre_and_gap(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) y of the mouth slot's mid line and (N,) its half height at x (metres)."""
    t = np.clip(x / MOUTH_HALF_WIDTH, -1.0, 1.0)
    return STOMION[1] - 0.0008 * t * t, _MOUTH_HALF_GAP * np.sqrt(1.0 - t * t)
