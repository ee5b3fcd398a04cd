"""The head's signed distance function: smooth CSG of primitives, (N, 3) points in metres
in, (N,) approximate signed distances (metres) out."""
from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from nphm_core.sources.synthetic_head.design import (
    ARCH_RADIUS,
    CAVITY_CENTRE,
    CAVITY_RADII,
    EAR_CENTRE,
    EAR_FRAME,
    EYE_CENTRE,
    EYE_RADIUS,
    FISSURE_HALF_WIDTH,
    LID_GAP,
    LID_RADIUS,
    MOUTH_HALF_WIDTH,
    NECK_BOTTOM_Y,
    NOSTRIL_CENTRE,
    NOSTRIL_RADII,
    NOSTRIL_ROTATION,
    SLOT_BACK_Z,
    STOMION,
    bend_to_arch,
    fissure_lids,
    mirror_x,
    rotation_x,
    rotation_y,
    row_norm,
    slot_centre_and_gap,
    smoothstep,
)

# Signed distance primitives: (N, 3) points in, (N,) approximate distances out (metres,
# negative inside).


def sd_ellipsoid(points: np.ndarray, centre: np.ndarray, radii: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
    """Inigo Quilez's ellipsoid bound; ``rotation`` columns are the ellipsoid's axes."""
    local = points - centre
    if rotation is not None:
        local = local @ rotation
    k0 = row_norm(local / radii)
    k1 = row_norm(local / (np.asarray(radii) ** 2))
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _sd_sphere(points, centre, radius):
    return row_norm(points - centre) - radius


def _sd_capsule(points, start, end, radius):
    axis = end - start
    t = np.clip((points - start) @ axis / (axis @ axis), 0.0, 1.0)
    return row_norm(points - start - t[:, None] * axis) - radius


def _sd_round_cone(points, start, end, radius_start, radius_end):
    """Two spheres and the cone tangent to both (Inigo Quilez's formula)."""
    axis = end - start
    length_sq = axis @ axis
    radius_diff = radius_start - radius_end
    a2 = length_sq - radius_diff**2
    local = points - start
    y = local @ axis
    z = y - length_sq
    x2 = np.sum((local * length_sq - axis[None] * y[:, None]) ** 2, axis=1)
    y2 = y * y * length_sq
    z2 = z * z * length_sq
    k = np.sign(radius_diff) * radius_diff * radius_diff * x2
    dist = (np.sqrt(x2 * a2 / length_sq) + y * radius_diff) / length_sq - radius_start
    dist = np.where(np.sign(y) * a2 * y2 < k, np.sqrt(x2 + y2) / length_sq - radius_start, dist)
    return np.where(np.sign(z) * a2 * z2 > k, np.sqrt(x2 + z2) / length_sq - radius_end, dist)


def _smooth_union(a, b, blend):
    """Polynomial smooth minimum; ``blend`` (metres) is the width of the fillet."""
    h = np.clip(0.5 + 0.5 * (b - a) / blend, 0.0, 1.0)
    return b + (a - b) * h - blend * h * (1.0 - h)


def _smooth_subtract(a, b, blend):
    """``a`` minus ``b`` with a rounded edge of width ``blend``."""
    return -_smooth_union(-a, b, blend)


@dataclasses.dataclass(frozen=True)
class _Shape:
    """A primitive: its distance (or, for bumps, offset) function and an axis-aligned box
    that contains everything it affects.

    ``mirrored`` shapes are defined on the subject's left and evaluated on x-folded points,
    which makes a symmetric pair from one primitive.
    """

    distance: Callable[[np.ndarray], np.ndarray]
    low: np.ndarray
    high: np.ndarray
    mirrored: bool = False


def _ellipsoid(centre, radii, rotation=None, mirrored=False):
    centre, radii = np.asarray(centre, dtype=np.float64), np.asarray(radii, dtype=np.float64)
    reach = radii.max()
    return _Shape(lambda p: sd_ellipsoid(p, centre, radii, rotation), centre - reach, centre + reach, mirrored)


def _sphere(centre, radius, mirrored=False):
    centre = np.asarray(centre, dtype=np.float64)
    return _Shape(lambda p: _sd_sphere(p, centre, radius), centre - radius, centre + radius, mirrored)


def _capsule(start, end, radius):
    ends = np.array([start, end], dtype=np.float64)
    return _Shape(lambda p: _sd_capsule(p, ends[0], ends[1], radius), ends.min(0) - radius, ends.max(0) + radius)


def _round_cone(start, end, radius_start, radius_end, scale=(1.0, 1.0, 1.0)):
    """Round cone evaluated in a space scaled by ``scale`` (an elliptical cross-section)."""
    ends = np.array([start, end], dtype=np.float64)
    scale = np.asarray(scale, dtype=np.float64)
    reach = max(radius_start, radius_end)
    return _Shape(
        lambda p: _sd_round_cone(p * scale, ends[0], ends[1], radius_start, radius_end),
        (ends.min(0) - reach) / scale, (ends.max(0) + reach) / scale,
    )


def _arch_ellipsoid(centre, radii):
    """Ellipsoid bent around the dental arch (a lip)."""
    centre, radii = np.asarray(centre, dtype=np.float64), np.asarray(radii, dtype=np.float64)
    setback = radii[0] ** 2 / (2.0 * ARCH_RADIUS)
    low = centre - radii - np.array([0.0, 0.0, setback])
    return _Shape(lambda p: sd_ellipsoid(bend_to_arch(p), centre, radii), low, centre + radii)


def _tapered_ellipsoid(centre, radii, axis, start, end, narrowing):
    """Ellipsoid whose width (x) shrinks by the fraction ``narrowing`` as coordinate
    ``axis`` goes from ``start`` to ``end`` (a face oval, a mandible)."""
    centre, radii = np.asarray(centre, dtype=np.float64), np.asarray(radii, dtype=np.float64)

    def distance(points):
        width = 1.0 - narrowing * smoothstep((points[:, axis] - start) / (end - start))
        squeezed = points.copy()
        squeezed[:, 0] = centre[0] + (points[:, 0] - centre[0]) / width
        return sd_ellipsoid(squeezed, centre, radii) * width

    reach = radii.max()
    return _Shape(distance, centre - reach, centre + reach)


def _bump(centre, support, height, rotation=None, mirrored=False):
    """Smooth compact offset of the surface: ``height`` metres outwards at the centre
    (negative: a hollow), zero outside the ellipsoid of semi-axes ``support``."""
    centre, support = np.asarray(centre, dtype=np.float64), np.asarray(support, dtype=np.float64)

    def offset(points):
        local = points - centre
        if rotation is not None:
            local = local @ rotation
        local = local / support
        return height * np.clip(1.0 - np.einsum("ij,ij->i", local, local), 0.0, None) ** 3

    reach = support.max()
    return _Shape(offset, centre - reach, centre + reach, mirrored)


def _ear_part(offset, radii):
    """Ellipsoid in the left ear's frame, ``offset`` from the ear centre in that frame."""
    return _ellipsoid(EAR_CENTRE + EAR_FRAME @ np.asarray(offset), radii, EAR_FRAME, mirrored=True)


_FISSURE_REACH = 0.009
"""How far beyond the lid shell the opening cuts, so the nasal side of the orbit does not
cover the inner corner."""


def _fissure_sd(points):
    """Almond-shaped lid opening of the left eye, extruded along z (frontal projection)
    through everything within a few millimetres of the lid shell."""
    local = points - EYE_CENTRE
    upper, lower = fissure_lids(local[:, 0])
    vertical = np.maximum(local[:, 1] - upper, lower - local[:, 1])
    horizontal = np.abs(local[:, 0]) - FISSURE_HALF_WIDTH
    radial = row_norm(local) - (LID_RADIUS + _FISSURE_REACH)
    front = -0.002 - local[:, 2]
    return np.maximum.reduce([vertical, horizontal, radial, front])


def mouth_slot_sd(points: np.ndarray) -> np.ndarray:
    """Thin slot between the lips going back into an ellipsoidal oral cavity.

    The slot's ends slant inwards over the first 2 mm, so a frontal ray near a mouth
    corner meets the end wall just behind the lips instead of the back of the cavity.
    """
    bent = bend_to_arch(points)
    centre_y, half_gap = slot_centre_and_gap(bent[:, 0])
    depth = np.maximum(STOMION[2] + 0.0005 - bent[:, 2], 0.0)
    slot = np.maximum.reduce([
        np.abs(bent[:, 1] - centre_y) - half_gap,
        np.abs(bent[:, 0]) - (MOUTH_HALF_WIDTH - 2.0 * np.minimum(depth, 0.002)),
        (SLOT_BACK_Z - 0.004) - bent[:, 2],
    ])
    return np.minimum(slot, sd_ellipsoid(bent, CAVITY_CENTRE, CAVITY_RADII))


# The head SDF.

_UNION, _SUBTRACT, _OFFSET = "union", "subtract", "offset"


def _head_operations():
    """The head as an ordered list of (operation, shape, blend) CSG steps."""
    fissure_reach = LID_RADIUS + _FISSURE_REACH
    return [
        # Cranium, forehead and occiput.
        (_UNION, _ellipsoid([0.0, 0.032, -0.008], [0.0745, 0.097, 0.097]), 0.0),
        (_UNION, _ellipsoid([0.0, 0.050, 0.019], [0.064, 0.070, 0.066]), 0.02),
        (_UNION, _ellipsoid([0.0, 0.008, -0.042], [0.060, 0.072, 0.064]), 0.02),
        # Face oval narrowing to the chin, mandible narrowing to the front, neck.
        (_UNION, _tapered_ellipsoid([0.0, -0.026, 0.030], [0.066, 0.080, 0.066], 1, -0.01, -0.11, 0.48), 0.025),
        (_UNION, _tapered_ellipsoid([0.0, -0.072, 0.022], [0.051, 0.030, 0.062], 2, 0.0, 0.085, 0.58), 0.02),
        (_UNION, _round_cone([0.0, -0.185, -0.002], [0.0, -0.055, -0.022], 0.056, 0.050, (1.0, 1.0, 1.08)), 0.025),
        # Brow ridge and glabella, cheekbones, orbital and temple hollows, cheek hollow,
        # chin, the fold under the lower lip, the upper-lip (maxilla) fullness.
        (_OFFSET, _bump([0.026, 0.030, 0.092], [0.026, 0.012, 0.018], 0.0020, rotation_y(0.5), mirrored=True), 0.0),
        (_OFFSET, _bump([0.0, 0.031, 0.096], [0.014, 0.011, 0.014], 0.0015), 0.0),
        (_OFFSET, _bump([0.047, -0.006, 0.064], [0.022, 0.015, 0.024], 0.0040, mirrored=True), 0.0),
        (_OFFSET, _bump([0.032, 0.009, 0.084], [0.021, 0.017, 0.022], -0.0060, mirrored=True), 0.0),
        (_OFFSET, _bump([0.064, 0.035, 0.040], [0.018, 0.025, 0.030], -0.0030, mirrored=True), 0.0),
        (_OFFSET, _bump([0.046, -0.040, 0.062], [0.018, 0.018, 0.022], -0.0020, mirrored=True), 0.0),
        (_OFFSET, _bump([0.0, -0.090, 0.090], [0.018, 0.016, 0.020], 0.0055), 0.0),
        (_OFFSET, _bump([0.0, -0.071, 0.097], [0.018, 0.008, 0.016], -0.0010), 0.0),
        (_OFFSET, _bump([0.0, -0.040, 0.090], [0.030, 0.020, 0.022], 0.0040), 0.0),
        # Lid shells.
        (_UNION, _sphere(EYE_CENTRE, LID_RADIUS, mirrored=True), 0.005),
        # Nose: bridge, tip, body, alae, columella, nostrils.
        (_UNION, _round_cone([0.0, 0.014, 0.0915], [0.0, -0.013, 0.1105], 0.0050, 0.0060), 0.004),
        (_UNION, _sphere([0.0, -0.0165, 0.1125], 0.0072), 0.006),
        (_UNION, _ellipsoid([0.0, -0.012, 0.094], [0.0105, 0.020, 0.013], rotation_x(-0.35)), 0.005),
        (_UNION, _ellipsoid([0.0125, -0.0225, 0.0995], [0.0050, 0.0055, 0.0072], mirrored=True), 0.006),
        (_UNION, _capsule([0.0, -0.0235, 0.1090], [0.0, -0.0295, 0.1015], 0.0030), 0.003),
        (_SUBTRACT, _ellipsoid(NOSTRIL_CENTRE, NOSTRIL_RADII, NOSTRIL_ROTATION, mirrored=True), 0.0012),
        # Lips.
        (_UNION, _arch_ellipsoid([0.0, -0.0470, 0.0990], [0.0250, 0.0068, 0.0092]), 0.006),
        (_UNION, _arch_ellipsoid([0.0, -0.0592, 0.0958], [0.0230, 0.0078, 0.0098]), 0.006),
        # Ears: root, flap, lobe, scapha (leaving the helix rim), concha.
        (_UNION, _ellipsoid([0.066, -0.002, -0.010], [0.008, 0.018, 0.012], mirrored=True), 0.006),
        (_UNION, _ear_part([0.0, 0.0, 0.0], [0.0055, 0.0320, 0.0190]), 0.006),
        (_UNION, _ear_part([-0.0005, -0.0265, 0.0035], [0.0045, 0.0095, 0.0085]), 0.004),
        (_SUBTRACT, _ear_part([0.0062, 0.0045, -0.0015], [0.0030, 0.0230, 0.0135]), 0.0015),
        (_SUBTRACT, _ear_part([0.0032, -0.0050, 0.0055], [0.0045, 0.0105, 0.0080]), 0.0015),
        # Eye sockets, lid openings, mouth slot and cavity.
        (_SUBTRACT, _sphere(EYE_CENTRE, EYE_RADIUS + LID_GAP, mirrored=True), 0.0),
        (_SUBTRACT, _Shape(_fissure_sd, EYE_CENTRE - fissure_reach, EYE_CENTRE + fissure_reach, True), 0.0008),
        (_SUBTRACT, _Shape(mouth_slot_sd, np.array([-0.03, -0.07, 0.030]), np.array([0.03, -0.040, 0.115])), 0.0008),
    ]


_HEAD_OPERATIONS = _head_operations()

SDF_CLAMP = 0.02
"""Default clamp of SDF values (metres): values within it are exact, beyond it only the
sign is. Clamping is what makes skipping primitives far from the points exact."""


def head_sd(points: np.ndarray, clamp: float = SDF_CLAMP) -> np.ndarray:
    """(N,) signed distance to the head surface (without eyeballs), design frame, metres.

    Values are exact within +-``clamp`` of the surface and clamped beyond it; the sign is
    always right. Only primitives whose box (grown by ``clamp`` and the blend) meets the
    points' box are evaluated, so spatially coherent batches are much faster.
    """
    folded = mirror_x(points)
    bounds = {False: (points.min(axis=0), points.max(axis=0)), True: (folded.min(axis=0), folded.max(axis=0))}
    value = np.full(len(points), clamp)
    for operation, shape, blend in _HEAD_OPERATIONS:
        low, high = bounds[shape.mirrored]
        reach = blend + clamp
        if np.any(low > shape.high + reach) or np.any(high < shape.low - reach):
            continue
        distance = shape.distance(folded if shape.mirrored else points)
        if operation == _OFFSET:
            value = value - distance
        elif operation == _UNION:
            value = _smooth_union(value, distance, blend) if blend > 0 else np.minimum(value, distance)
        else:
            value = _smooth_subtract(value, distance, blend) if blend > 0 else np.maximum(value, -distance)
    value = np.maximum(value, NECK_BOTTOM_Y - points[:, 1])
    return np.clip(value, -clamp, clamp)
