"""A procedural head model in FLAME's format, built from this code alone (no scan data).

:func:`build_synthetic_head_model` makes a bald human head with neck, ears, eyeballs and a
mouth that opens, rigged and parameterised like FLAME, with a painted albedo that
MediaPipe's face mesh detects. It stands in for FLAME or ICT-FaceKit where neither may be
used, and it is deterministic for a given seed.

Frame and units: the FLAME frame (metres, +y up, +z out of the face, +x towards the
subject's left). x = 0 is the symmetry plane; the vertex centroid is at the origin in y
and z (and within a millimetre of it in x). Outer eye corners are 91.4 mm apart, inner
37.2 mm, mouth corners 48.4 mm, the jaw contour ends 145 mm; the nose tip is at z = 0.079.

How the parts are made:

- Geometry: a signed distance function of smooth CSG (ellipsoids, capsules, round cones
  and compact bumps) for cranium, forehead and brow ridge, orbits with lid shells and
  almond-shaped openings, nose with nostrils, cheekbones, lips, chin, jaw, ears and neck.
  It is sampled on a rectilinear grid (0.9 mm over the face, up to 2.5 mm behind),
  meshed by marching cubes and decimated with a quadric edge collapse weighted towards
  the face (pymeshlab; without it, uniformly with fast-simplification) to about 12k
  vertices, closed. Two closed eyeballs (cornea, iris and pupil rings, about 800
  vertices each) sit in the lid shells. A slot between the lips (3 mm open at rest) leads
  to an oral cavity, so rotating the jaw opens the mouth onto a dark interior.
- Rig: FLAME's joints global, neck, jaw, left_eye, right_eye (parents -1, 0, 1, 1, 1),
  regressed from a few vertices each. **Jaw opening is a positive rotation about +x**
  (pose[6] > 0: the chin, in front of the joint, swings down and back); jaw left/right is
  a rotation of the same joint about y. Skinning: lower lip, chin and jaw -> jaw, split
  sharply across the slot and fading over one to a few centimetres across the cheeks,
  behind the jaw joint and down the throat; eyeballs -> eye joints; lower neck -> global;
  the rest -> neck.
- posedirs: zero except a jaw-opening corrective on sin(jaw angle about x): the cheek
  skin around the mouth corners is pulled inwards (up to 4 mm per radian) and the skin
  under the chin forwards (2 mm per radian).
- Identity (the first ``num_shape`` shapedirs components, coefficients ~ N(0, 1)):
  44 designed anatomical variations (overall and anisotropic scale, lower-face
  length, jaw width, chin, nose, cheekbones, brows, forehead, cranium, eye spacing, lips,
  mouth, ears, neck, a few small asymmetries) and seeded random mirror-pair bumps, made
  into orthogonal principal components of decreasing variance by an SVD. Head size
  varies by 3.5-4 % (one standard deviation), nose and chin by a few millimetres.
- Expressions (the remaining components, weights in [0, 1], names in
  ``expression_names``): ARKit-style blendshapes; ``_L`` is the subject's left (+x). Mouth
  shapes move up to 5-8 mm, brows about 4 mm. eyeBlink lowers the upper lid onto the
  lower one (the decimated lids crease a little when closed). Jaw opening and jaw
  left/right are joint rotations, not blendshapes; jawForward is a blendshape.
- Regions: FACE (forehead to chin, ear to ear in front), HEAD (scalp, ears, back), MOUTH
  (slot walls behind the inner lips and the oral cavity), EYE (eyeballs), NECK.
- Albedo: skin with seeded low-frequency variation and redder cheeks, dark brows, red
  lips darkening into the mouth, lash lines, darker nostrils, dark mouth interior, white
  sclera, seeded iris colour, black pupil. No hair is painted.
- Landmarks: iBUG-68 in Multi-PIE order as barycentric points. The 51 inner points sit
  under frontal (x, y) positions that began on the modelled and painted features and were
  then moved to where MediaPipe's face mesh, mapped to iBUG-68 as in NPHM-FACTS.md (pairs
  averaged), puts them on renders of random identities; the contour (0-16) lies on the
  frontal silhouette of cheeks and jaw.

``seed`` drives the random identity components, the skin variation and the iris colour;
the template, rig, expressions and landmarks do not depend on it. A build takes about
5 s on two cores: callers that need the model often should cache it
(:meth:`MorphableModel.save` / :func:`nphm_core.morphable.load_model`).
"""
from __future__ import annotations

import dataclasses
import logging
from typing import Callable

import numpy as np
import scipy.sparse
import trimesh
from scipy.optimize import nnls
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from nphm_core.morphable import MorphableModel, Region

_LOG = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------
# Small geometric helpers. Points are (N, 3) float64 arrays in metres.
# ---------------------------------------------------------------------------------------


def _row_norm(vectors):
    return np.sqrt(np.einsum("ij,ij->i", vectors, vectors))


def _smoothstep(t):
    """Cubic step: 0 for t <= 0, 1 for t >= 1, smooth between."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _sigmoid(t):
    return 0.5 * (1.0 + np.tanh(0.5 * t))


def _rotation_x(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rotation_y(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


_MIRROR = np.array([-1.0, 1.0, 1.0])
"""Multiply by this to mirror a point or vector across the symmetry plane x = 0."""


def _mirror_x(points):
    """Fold space about the symmetry plane, so one left-side primitive makes a pair."""
    folded = points.copy()
    folded[:, 0] = np.abs(folded[:, 0])
    return folded


# ---------------------------------------------------------------------------------------
# Head layout in the design frame: FLAME axes and metres, origin midway between the ear
# canals. The built model is moved to its vertex centroid (in y and z) at the end. Paired
# features are given for the subject's left (+x).
# ---------------------------------------------------------------------------------------

_EYE_CENTRE = np.array([0.031875, 0.010, 0.0685])
"""Centre of the left lid shell and of the eye socket."""
_EYE_RADIUS = 0.0120
_LID_GAP = 0.0006
_LID_RADIUS = _EYE_RADIUS + 0.0024
_EYEBALL_CENTRE = _EYE_CENTRE + np.array([0.0, 0.0, 0.0013])
"""The eyeball sits a little forward in its lid shell (the excess is hidden inside the
lids) so that the eye seen through the opening is close to the lid margin in depth."""
_FISSURE_HALF_WIDTH = 0.0135
_FISSURE_UPPER = 0.0047
_FISSURE_LOWER = 0.0036
_CANTHAL_TILT = 0.0012
"""Lid opening: half width, upper and lower heights at the middle, outer-corner rise."""

_STOMION = np.array([0.0, -0.052, 0.0995])
_MOUTH_HALF_WIDTH = 0.0240
_MOUTH_HALF_GAP = 0.0015
"""Half height of the mouth slot in the middle at rest (it closes towards the corners)."""
_ARCH_RADIUS = 0.036
"""Radius (top view) of the dental arch that the lips and the slot follow."""
_SLOT_BACK_Z = 0.072
_MOUTH_INTERIOR_DEPTH = 0.001
"""Slot walls behind (arch-straightened) z = stomion z + this, about 6 mm behind the lip
fronts, are mouth interior; the walls in front of it are the inner lips."""
_CAVITY_CENTRE = np.array([0.0, _STOMION[1] - 0.004, 0.058])
_CAVITY_RADII = np.array([0.021, 0.011, 0.020])

_NOSTRIL_CENTRE = np.array([0.0066, -0.0282, 0.1040])
_NOSTRIL_RADII = np.array([0.0032, 0.0022, 0.0055])
_NOSTRIL_ROTATION = _rotation_y(0.35)

_EAR_CENTRE = np.array([0.077, 0.001, -0.021])
_EAR_FRAME = _rotation_y(np.radians(28.0)) @ _rotation_x(np.radians(-12.0))
"""Left ear flap: flared 28 degrees out at the back, tilted 12 degrees back."""

_NECK_BOTTOM_Y = -0.170


def _bend_to_arch(points, centre=_STOMION, radius=_ARCH_RADIUS):
    """Straighten the dental arch: points on a circle of ``radius`` (top view) through
    ``centre`` map to the plane z = centre z, so straight lip primitives follow the arch."""
    bent = points.copy()
    bent[:, 2] = bent[:, 2] + (bent[:, 0] - centre[0]) ** 2 / (2.0 * radius)
    return bent


def _fissure_lids(lateral):
    """Eyelid margins of the left eye in frontal projection.

    Args:
        lateral: (N,) x offset from the eye centre, metres (+ towards the outer corner).

    Returns:
        upper, lower: (N,) y offsets of the upper and lower lid margins from the eye centre.
    """
    t = np.clip(lateral / _FISSURE_HALF_WIDTH, -1.0, 1.0)
    bulge = 1.0 - t * t
    mid = _CANTHAL_TILT * t
    return mid + _FISSURE_UPPER * bulge * (1.0 - 0.15 * t), mid - _FISSURE_LOWER * bulge * (1.0 + 0.2 * t)


def _slot_centre_and_gap(x):
    """(N,) y of the mouth slot's mid line and (N,) its half height at x (metres)."""
    t = np.clip(x / _MOUTH_HALF_WIDTH, -1.0, 1.0)
    return _STOMION[1] - 0.0008 * t * t, _MOUTH_HALF_GAP * np.sqrt(1.0 - t * t)


# ---------------------------------------------------------------------------------------
# Signed distance primitives: (N, 3) points in, (N,) approximate distances out (metres,
# negative inside).
# ---------------------------------------------------------------------------------------


def _sd_ellipsoid(points, centre, radii, rotation=None):
    """Inigo Quilez's ellipsoid bound; ``rotation`` columns are the ellipsoid's axes."""
    local = points - centre
    if rotation is not None:
        local = local @ rotation
    k0 = _row_norm(local / radii)
    k1 = _row_norm(local / (np.asarray(radii) ** 2))
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _sd_sphere(points, centre, radius):
    return _row_norm(points - centre) - radius


def _sd_capsule(points, start, end, radius):
    axis = end - start
    t = np.clip((points - start) @ axis / (axis @ axis), 0.0, 1.0)
    return _row_norm(points - start - t[:, None] * axis) - radius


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
    return _Shape(lambda p: _sd_ellipsoid(p, centre, radii, rotation), centre - reach, centre + reach, mirrored)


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
    setback = radii[0] ** 2 / (2.0 * _ARCH_RADIUS)
    low = centre - radii - np.array([0.0, 0.0, setback])
    return _Shape(lambda p: _sd_ellipsoid(_bend_to_arch(p), centre, radii), low, centre + radii)


def _tapered_ellipsoid(centre, radii, axis, start, end, narrowing):
    """Ellipsoid whose width (x) shrinks by the fraction ``narrowing`` as coordinate
    ``axis`` goes from ``start`` to ``end`` (a face oval, a mandible)."""
    centre, radii = np.asarray(centre, dtype=np.float64), np.asarray(radii, dtype=np.float64)

    def distance(points):
        width = 1.0 - narrowing * _smoothstep((points[:, axis] - start) / (end - start))
        squeezed = points.copy()
        squeezed[:, 0] = centre[0] + (points[:, 0] - centre[0]) / width
        return _sd_ellipsoid(squeezed, centre, radii) * width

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
    return _ellipsoid(_EAR_CENTRE + _EAR_FRAME @ np.asarray(offset), radii, _EAR_FRAME, mirrored=True)


_FISSURE_REACH = 0.009
"""How far beyond the lid shell the opening cuts, so the nasal side of the orbit does not
cover the inner corner."""


def _fissure_sd(points):
    """Almond-shaped lid opening of the left eye, extruded along z (frontal projection)
    through everything within a few millimetres of the lid shell."""
    local = points - _EYE_CENTRE
    upper, lower = _fissure_lids(local[:, 0])
    vertical = np.maximum(local[:, 1] - upper, lower - local[:, 1])
    horizontal = np.abs(local[:, 0]) - _FISSURE_HALF_WIDTH
    radial = _row_norm(local) - (_LID_RADIUS + _FISSURE_REACH)
    front = -0.002 - local[:, 2]
    return np.maximum.reduce([vertical, horizontal, radial, front])


def _mouth_slot_sd(points):
    """Thin slot between the lips going back into an ellipsoidal oral cavity.

    The slot's ends slant inwards over the first 2 mm, so a frontal ray near a mouth
    corner meets the end wall just behind the lips instead of the back of the cavity.
    """
    bent = _bend_to_arch(points)
    centre_y, half_gap = _slot_centre_and_gap(bent[:, 0])
    depth = np.maximum(_STOMION[2] + 0.0005 - bent[:, 2], 0.0)
    slot = np.maximum.reduce([
        np.abs(bent[:, 1] - centre_y) - half_gap,
        np.abs(bent[:, 0]) - (_MOUTH_HALF_WIDTH - 2.0 * np.minimum(depth, 0.002)),
        (_SLOT_BACK_Z - 0.004) - bent[:, 2],
    ])
    return np.minimum(slot, _sd_ellipsoid(bent, _CAVITY_CENTRE, _CAVITY_RADII))


# ---------------------------------------------------------------------------------------
# The head SDF.
# ---------------------------------------------------------------------------------------

_UNION, _SUBTRACT, _OFFSET = "union", "subtract", "offset"


def _head_operations():
    """The head as an ordered list of (operation, shape, blend) CSG steps."""
    fissure_reach = _LID_RADIUS + _FISSURE_REACH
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
        (_OFFSET, _bump([0.026, 0.030, 0.092], [0.026, 0.012, 0.018], 0.0020, _rotation_y(0.5), mirrored=True), 0.0),
        (_OFFSET, _bump([0.0, 0.031, 0.096], [0.014, 0.011, 0.014], 0.0015), 0.0),
        (_OFFSET, _bump([0.047, -0.006, 0.064], [0.022, 0.015, 0.024], 0.0040, mirrored=True), 0.0),
        (_OFFSET, _bump([0.032, 0.009, 0.084], [0.021, 0.017, 0.022], -0.0060, mirrored=True), 0.0),
        (_OFFSET, _bump([0.064, 0.035, 0.040], [0.018, 0.025, 0.030], -0.0030, mirrored=True), 0.0),
        (_OFFSET, _bump([0.046, -0.040, 0.062], [0.018, 0.018, 0.022], -0.0020, mirrored=True), 0.0),
        (_OFFSET, _bump([0.0, -0.090, 0.090], [0.018, 0.016, 0.020], 0.0055), 0.0),
        (_OFFSET, _bump([0.0, -0.071, 0.097], [0.018, 0.008, 0.016], -0.0010), 0.0),
        (_OFFSET, _bump([0.0, -0.040, 0.090], [0.030, 0.020, 0.022], 0.0040), 0.0),
        # Lid shells.
        (_UNION, _sphere(_EYE_CENTRE, _LID_RADIUS, mirrored=True), 0.005),
        # Nose: bridge, tip, body, alae, columella, nostrils.
        (_UNION, _round_cone([0.0, 0.014, 0.0915], [0.0, -0.013, 0.1105], 0.0050, 0.0060), 0.004),
        (_UNION, _sphere([0.0, -0.0165, 0.1125], 0.0072), 0.006),
        (_UNION, _ellipsoid([0.0, -0.012, 0.094], [0.0105, 0.020, 0.013], _rotation_x(-0.35)), 0.005),
        (_UNION, _ellipsoid([0.0125, -0.0225, 0.0995], [0.0050, 0.0055, 0.0072], mirrored=True), 0.006),
        (_UNION, _capsule([0.0, -0.0235, 0.1090], [0.0, -0.0295, 0.1015], 0.0030), 0.003),
        (_SUBTRACT, _ellipsoid(_NOSTRIL_CENTRE, _NOSTRIL_RADII, _NOSTRIL_ROTATION, mirrored=True), 0.0012),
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
        (_SUBTRACT, _sphere(_EYE_CENTRE, _EYE_RADIUS + _LID_GAP, mirrored=True), 0.0),
        (_SUBTRACT, _Shape(_fissure_sd, _EYE_CENTRE - fissure_reach, _EYE_CENTRE + fissure_reach, True), 0.0008),
        (_SUBTRACT, _Shape(_mouth_slot_sd, np.array([-0.03, -0.07, 0.030]), np.array([0.03, -0.040, 0.115])), 0.0008),
    ]


_HEAD_OPERATIONS = _head_operations()

_SDF_CLAMP = 0.02
"""Default clamp of SDF values (metres): values within it are exact, beyond it only the
sign is. Clamping is what makes skipping primitives far from the points exact."""


def _head_sd(points, clamp=_SDF_CLAMP):
    """(N,) signed distance to the head surface (without eyeballs), design frame, metres.

    Values are exact within +-``clamp`` of the surface and clamped beyond it; the sign is
    always right. Only primitives whose box (grown by ``clamp`` and the blend) meets the
    points' box are evaluated, so spatially coherent batches are much faster.
    """
    folded = _mirror_x(points)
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
    value = np.maximum(value, _NECK_BOTTOM_Y - points[:, 1])
    return np.clip(value, -clamp, clamp)


# ---------------------------------------------------------------------------------------
# Surface extraction on a rectilinear grid, fine over the face and coarse behind it.
# ---------------------------------------------------------------------------------------

_GRID_AXES = (
    # (low, high, [(fine_low, fine_high, fine_spacing), ...], coarse spacing), metres.
    (-0.100, 0.100, [(-0.050, 0.050, 0.0009)], 0.0016),
    (-0.178, 0.142, [(-0.112, 0.046, 0.0009)], 0.0022),
    (-0.122, 0.136, [(0.052, 0.136, 0.0009), (-0.050, 0.045, 0.0016)], 0.0025),
)
_BLOCK = 4
"""Grid nodes per block edge: the SDF is first sampled at block corners, then exactly only
in blocks that may contain the surface; the others keep their corner value."""
_TILE = 16
"""Grid nodes per tile edge: the unit of spatially coherent SDF batches."""
_FINE_CLAMP = 0.004
"""Clamp for the exact samples near the surface: marching cubes uses a few voxels only."""
_HEAD_FACE_COUNT = 24000
"""Triangles of the decimated head surface (about half as many vertices)."""


def _axis_coordinates(low, high, fine_bands, coarse_spacing):
    """(4m + 1,) increasing grid coordinates whose spacing shrinks smoothly in fine bands."""
    probe = np.linspace(low, high, 4001)
    spacing = np.full_like(probe, coarse_spacing)
    ramp = 0.006
    for band_low, band_high, fine in fine_bands:
        inside = np.clip(np.minimum(probe - band_low, band_high - probe) / ramp + 0.5, 0.0, 1.0)
        spacing = np.minimum(spacing, coarse_spacing + (fine - coarse_spacing) * inside)
    cumulative = np.concatenate([[0.0], np.cumsum(np.diff(probe) / spacing[1:])])
    count = int(np.ceil(cumulative[-1] / _BLOCK)) * _BLOCK + 1
    return np.interp(np.linspace(0.0, cumulative[-1], count), cumulative, probe)


def _head_sd_at_nodes(axes, index, clamp):
    """(N,) SDF at the grid nodes ``index`` (3 arrays of (N,) node indices), in tiles."""
    tile_key = np.ravel_multi_index(tuple(i // _TILE for i in index), tuple(len(a) // _TILE + 1 for a in axes))
    order = np.argsort(tile_key, kind="stable")
    points = np.stack([axes[k][index[k][order]] for k in range(3)], axis=1)
    splits = np.flatnonzero(np.diff(tile_key[order])) + 1
    values = np.empty(len(order))
    values[order] = np.concatenate([_head_sd(chunk, clamp) for chunk in np.split(points, splits)])
    return values


def _sample_head_sdf(axes):
    """(nx, ny, nz) float32 SDF on the grid: exact near the surface, blockwise elsewhere."""
    shape = tuple(len(axis) for axis in axes)
    corner_axes = [axis[::_BLOCK] for axis in axes]
    corner_shape = tuple(len(axis) for axis in corner_axes)
    every_corner = np.unravel_index(np.arange(np.prod(corner_shape)), corner_shape)
    corners = _head_sd_at_nodes(corner_axes, every_corner, _SDF_CLAMP).reshape(corner_shape)

    # A block may hold surface only if a corner is within (about) a block diagonal of it.
    nearest_corner = np.abs(corners)
    for axis in range(3):
        nearest_corner = np.minimum(np.delete(nearest_corner, -1, axis), np.delete(nearest_corner, 0, axis))
    edges = [np.diff(axis) for axis in corner_axes]
    diagonal = np.sqrt(edges[0][:, None, None] ** 2 + edges[1][None, :, None] ** 2 + edges[2][None, None, :] ** 2)
    near_surface = nearest_corner < 1.1 * diagonal

    values, active = corners, near_surface
    for axis in range(3):
        values = np.repeat(values, _BLOCK, axis=axis)
        active = np.repeat(active, _BLOCK, axis=axis)
    values = values[: shape[0], : shape[1], : shape[2]].astype(np.float32)
    exact = np.zeros(shape, dtype=bool)
    exact[:-1, :-1, :-1] = active
    # Nodes on a block's far faces belong to it too.
    exact[1:, :, :] |= exact[:-1, :, :].copy()
    exact[:, 1:, :] |= exact[:, :-1, :].copy()
    exact[:, :, 1:] |= exact[:, :, :-1].copy()
    index = np.nonzero(exact)
    values[index] = _head_sd_at_nodes(axes, index, _FINE_CLAMP)
    return values


def _signed_volume(vertices, faces):
    corners = vertices[faces]
    return float(np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum() / 6.0)


def _marching_cubes_surface():
    """Fine closed mesh of the head SDF: (N, 3) float64 metres, (F, 3) int64 outward."""
    axes = [_axis_coordinates(*axis) for axis in _GRID_AXES]
    grid_vertices, faces, _, _ = marching_cubes(_sample_head_sdf(axes), 0.0)
    vertices = np.stack([np.interp(grid_vertices[:, k], np.arange(len(axes[k])), axes[k]) for k in range(3)], axis=1)
    faces = faces.astype(np.int64)
    if _signed_volume(vertices, faces) < 0:
        faces = faces[:, ::-1].copy()
    return vertices, faces


def _decimation_importance(vertices):
    """(N,) weight > 0 per vertex: how strongly the decimation keeps detail there.

    The face keeps far more vertices than the scalp and the neck, and the rows of the eyes
    and the mouth, whose painted edges need small triangles, more still.
    """
    x, y, z = vertices.T
    front = _smoothstep(z / 0.06) * _smoothstep((0.085 - y) / 0.03) * _smoothstep((y + 0.125) / 0.02)
    feature_rows = np.exp(-0.5 * ((y - 0.016) / 0.022) ** 2) + np.exp(-0.5 * ((y + 0.052) / 0.014) ** 2)
    features = (front * _smoothstep((z - 0.06) / 0.02) * np.clip(feature_rows, 0.0, 1.0)
                * _smoothstep((0.07 - np.abs(x)) / 0.02))
    return np.exp(3.0 * front + 1.5 * features)


def _decimate(vertices, faces, face_count):
    """Quadric edge collapse to ``face_count`` triangles, denser over the face."""
    import fast_simplification

    # A quick uniform pass first: the weighted pass is the slow one.
    coarse_vertices, coarse_faces = fast_simplification.simplify(vertices, faces, target_count=4 * face_count)
    # pymeshlab bundles an old libsqlite3; loading the interpreter's sqlite3 first keeps
    # later users of sqlite3 in this process (DVC, DVCLive) working.
    import sqlite3  # noqa: F401

    try:
        import pymeshlab
    except ImportError:
        _LOG.warning("pymeshlab is not installed: decimating uniformly, the face gets fewer vertices")
        return fast_simplification.simplify(coarse_vertices, coarse_faces, target_count=face_count)
    mesh_set = pymeshlab.MeshSet()
    mesh_set.add_mesh(pymeshlab.Mesh(
        vertex_matrix=coarse_vertices, face_matrix=coarse_faces.astype(np.int32),
        v_scalar_array=_decimation_importance(coarse_vertices),
    ))
    mesh_set.meshing_decimation_quadric_edge_collapse(
        targetfacenum=face_count, qualityweight=True, preservetopology=True,
        optimalplacement=True, planarquadric=True, qualitythr=0.4,
    )
    mesh = mesh_set.current_mesh()
    return np.asarray(mesh.vertex_matrix(), dtype=np.float64), np.asarray(mesh.face_matrix(), dtype=np.int64)


def _head_surface():
    """The head without eyeballs: (H, 3) float64 vertices (design frame, metres) and
    (F, 3) int64 outward triangles."""
    vertices, faces = _decimate(*_marching_cubes_surface(), _HEAD_FACE_COUNT)
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    mesh.remove_unreferenced_vertices()
    if not mesh.is_watertight:
        _LOG.warning("synthetic head surface is not watertight after decimation")
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


# ---------------------------------------------------------------------------------------
# Eyeballs: latitude rings about the gaze axis (+z) crowd at the pupil and iris edges so
# that vertex colours give crisp edges.
# ---------------------------------------------------------------------------------------

_PUPIL_ANGLE = 0.17
"""Polar angle (radians from the gaze axis) of the pupil edge, about 2 mm."""
_IRIS_ANGLE = 0.50
"""Polar angle of the iris edge (limbus), about 6 mm radius."""
_CORNEA_RADIUS = 0.0078
"""Radius of the corneal sphere that bulges (about 1 mm) over the iris."""
_EYEBALL_STRETCH = np.array([1.09, 1.0, 1.0])
"""The eyeball is a little wider than tall, so the sclera fills the corners of the lid
opening (which is wider than a 24 mm eyeball)."""
_EYE_RING_ANGLES = np.array([
    0.07, 0.14, 0.16, 0.18, 0.24, 0.32, 0.40, 0.46, 0.49, 0.51, 0.54, 0.62,
    0.74, 0.90, 1.10, 1.35, 1.65, 2.00, 2.40, 2.80,
])
_EYE_RING_SEGMENTS = 40


def _eyeball_mesh(centre):
    """Closed eyeball around ``centre`` gazing along +z.

    Returns:
        vertices: (M, 3) float64, design frame, metres.
        faces: (K, 3) int64, outward.
        polar: (M,) float64 angle of each vertex from the gaze axis, radians.
    """
    azimuth = np.linspace(0.0, 2.0 * np.pi, _EYE_RING_SEGMENTS, endpoint=False)
    theta, phi = np.meshgrid(_EYE_RING_ANGLES, azimuth, indexing="ij")
    polar = np.concatenate([[0.0], theta.ravel(), [np.pi]])
    around = np.concatenate([[0.0], phi.ravel(), [0.0]])
    directions = np.stack([np.sin(polar) * np.cos(around), np.sin(polar) * np.sin(around), np.cos(polar)], axis=1)
    # The eyeball is the union of the scleral sphere and a corneal sphere that meets it at
    # the limbus: distance from the centre to the corneal sphere along each direction.
    limbus_radius = _EYE_RADIUS * np.sin(_IRIS_ANGLE)
    cornea_offset = _EYE_RADIUS * np.cos(_IRIS_ANGLE) - np.sqrt(_CORNEA_RADIUS**2 - limbus_radius**2)
    off_axis = cornea_offset * np.sin(polar)
    to_cornea = cornea_offset * np.cos(polar) + np.sqrt(np.maximum(_CORNEA_RADIUS**2 - off_axis**2, 0.0))
    vertices = centre + np.maximum(_EYE_RADIUS, to_cornea)[:, None] * directions * _EYEBALL_STRETCH

    segments = _EYE_RING_SEGMENTS
    ring_start = 1 + segments * np.arange(len(_EYE_RING_ANGLES))
    step = np.arange(segments)
    following = (step + 1) % segments
    front_cap = np.stack([np.zeros(segments, dtype=np.int64), ring_start[0] + step, ring_start[0] + following], axis=1)
    back_pole = np.full(segments, len(vertices) - 1)
    back_cap = np.stack([back_pole, ring_start[-1] + following, ring_start[-1] + step], axis=1)
    here = (ring_start[:-1, None] + step[None]).ravel()
    beside = (ring_start[:-1, None] + following[None]).ravel()
    bands = np.concatenate([
        np.stack([here, here + segments, beside + segments], axis=1),
        np.stack([here, beside + segments, beside], axis=1),
    ])
    return vertices, np.concatenate([front_cap, bands, back_cap]).astype(np.int64), polar


# ---------------------------------------------------------------------------------------
# The assembled mesh and its regions.
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Parts:
    """Vertex ranges of the assembled mesh: the head surface, then the two eyeballs.

    ``eye_polar`` is (V,) float64: for eyeball vertices the angle from the gaze axis
    (radians), NaN for head vertices.
    """

    head: slice
    left_eye: slice
    right_eye: slice
    eye_polar: np.ndarray

    def eyes(self):
        """(vertex slice, (3,) eyeball centre) for the left, then the right eyeball."""
        return ((self.left_eye, _EYEBALL_CENTRE), (self.right_eye, _EYEBALL_CENTRE * _MIRROR))


def _assemble_mesh():
    """Head surface and eyeballs: (V, 3) float64 design frame, (F, 3) int64, parts."""
    head_vertices, head_faces = _head_surface()
    left_vertices, eye_faces, left_polar = _eyeball_mesh(_EYEBALL_CENTRE)
    right_vertices, _, right_polar = _eyeball_mesh(_EYEBALL_CENTRE * _MIRROR)
    head_count, eye_count = len(head_vertices), len(left_vertices)
    vertices = np.concatenate([head_vertices, left_vertices, right_vertices])
    faces = np.concatenate([head_faces, eye_faces + head_count, eye_faces + head_count + eye_count])
    parts = _Parts(
        head=slice(0, head_count),
        left_eye=slice(head_count, head_count + eye_count),
        right_eye=slice(head_count + eye_count, head_count + 2 * eye_count),
        eye_polar=np.concatenate([np.full(head_count, np.nan), left_polar, right_polar]),
    )
    return vertices, faces, parts


def _neck_line(z):
    """(N,) y below which the surface is neck: under the jaw, rising towards the nape."""
    return -0.088 - 0.33 * z


def _on_mouth_slot(vertices):
    """(V,) bool: on the carved slot walls or the oral cavity (or inside them)."""
    return _mouth_slot_sd(vertices) < 0.0008


def _mouth_interior(vertices):
    """(V,) bool: slot walls and oral cavity behind the inner lips."""
    return _on_mouth_slot(vertices) & (_bend_to_arch(vertices)[:, 2] < _STOMION[2] + _MOUTH_INTERIOR_DEPTH)


def _vertex_regions(vertices, parts):
    """(V,) uint8 :class:`Region` codes of design-frame vertices."""
    y, z = vertices[:, 1], vertices[:, 2]
    regions = np.full(len(vertices), Region.HEAD, dtype=np.uint8)
    neck = y < _neck_line(z)
    regions[(z > 0.005) & (y < 0.075) & ~neck] = Region.FACE
    regions[neck] = Region.NECK
    head = np.zeros(len(vertices), dtype=bool)
    head[parts.head] = True
    regions[head & _mouth_interior(vertices)] = Region.MOUTH
    regions[~head] = Region.EYE
    return regions


def _jaw_side(vertices):
    """(V,) in [0, 1]: 1 on the lower-jaw side of the mouth, 0 on the upper side.

    Across the mouth slot the switch is sub-millimetre (the lips part cleanly); past the
    mouth corners it widens to about a centimetre and the boundary rises towards the jaw
    joint, so the cheeks stretch smoothly when the jaw opens.
    """
    bent = _bend_to_arch(vertices)
    centre_y, _ = _slot_centre_and_gap(bent[:, 0])
    past_corner = np.abs(bent[:, 0]) - (_MOUTH_HALF_WIDTH - 0.004)
    boundary = centre_y + 0.024 * _smoothstep(past_corner / 0.04)
    width = 0.0003 + 0.010 * _smoothstep(past_corner / 0.022)
    return _sigmoid((boundary - bent[:, 1]) / width)


# ---------------------------------------------------------------------------------------
# Skinning: joints, regressor, weights.
# ---------------------------------------------------------------------------------------

_ROOT_JOINT = np.array([0.0, -0.160, -0.004])
_NECK_JOINT = np.array([0.0, -0.062, -0.016])
_JAW_JOINT = np.array([0.0, -0.010, 0.012])
"""Intended joints (design frame): the root at the neck base, the neck joint at the top of
the neck, the jaw joint between the temporomandibular joints (in front of and below the
ears). The eye joints are the eyeball centres."""


def _jaw_weight(vertices, parts):
    """(V,) jaw skinning weight before the neck/global split (0 on the eyeballs)."""
    y, z = vertices[:, 1], vertices[:, 2]
    # Broad fall-offs behind the jaw joint and under the jaw: the skin there stretches
    # instead of folding when the mandible swings down and back.
    ahead_of_ears = _smoothstep((z + 0.008) / 0.055)
    jaw_underside = -0.082 - 0.30 * z
    above_neck = _smoothstep((y - (jaw_underside - 0.060)) / 0.060)
    weight = _jaw_side(vertices) * ahead_of_ears * above_neck
    weight[parts.left_eye] = 0.0
    weight[parts.right_eye] = 0.0
    return weight


def _skinning_weights(vertices, parts, jaw_weight):
    """(V, 5) float64 weights, rows sum to one: eyeballs -> eye joints, lower lip, chin
    and jaw -> jaw, lower neck -> global, everything else -> neck."""
    global_share = _smoothstep((-0.118 - vertices[:, 1]) / 0.035)
    weights = np.zeros((len(vertices), 5))
    weights[:, 0] = global_share
    weights[:, 1] = (1.0 - global_share) * (1.0 - jaw_weight)
    weights[:, 2] = (1.0 - global_share) * jaw_weight
    for joint, (eye, _) in zip((3, 4), parts.eyes()):
        weights[eye] = 0.0
        weights[eye, joint] = 1.0
    return weights


def _regressor_row(points, target):
    """(K,) non-negative weights, summing to one, whose weighted mean of ``points`` (K, 3)
    is ``target`` (3,): a basic non-negative least-squares solution, so only a handful
    are non-zero. ``target`` must lie in the points' convex hull."""
    offsets_cm = (points - target).T * 100.0
    system = np.vstack([offsets_cm, np.full(len(points), 10.0)])
    weights, _ = nnls(system, np.array([0.0, 0.0, 0.0, 10.0]))
    return weights / weights.sum()


def _joint_regressor(vertices, regions, parts):
    """(5, V) csr regressor, rows sum to one (design-frame vertices in, joints out).

    Midline joints average mirror pairs of vertices, so they stay on the symmetry plane.
    """
    head = vertices[parts.head]
    partners = cKDTree(head).query(head * _MIRROR)[1]
    pair_centres = 0.5 * (head + head[partners])
    x, y, z = head.T
    candidates_of = (
        (y > -0.168) & (y < -0.150),
        (np.abs(y - _NECK_JOINT[1]) < 0.010) & (regions[parts.head] != Region.MOUTH),
        (np.abs(y - _JAW_JOINT[1]) < 0.010) & (np.abs(z - _JAW_JOINT[2]) < 0.012) & (np.abs(x) > 0.040),
    )
    rows, cols, values = [], [], []
    for joint, (mask, target) in enumerate(zip(candidates_of, (_ROOT_JOINT, _NECK_JOINT, _JAW_JOINT))):
        candidates = np.flatnonzero(mask)
        pair_weights = _regressor_row(pair_centres[candidates], target)
        for members in (candidates, partners[candidates]):
            rows.append(np.full(len(candidates), joint))
            cols.append(members)
            values.append(0.5 * pair_weights)
    for joint, (eye, centre) in zip((3, 4), parts.eyes()):
        candidates = np.arange(eye.start, eye.stop)
        rows.append(np.full(len(candidates), joint))
        cols.append(candidates)
        values.append(_regressor_row(vertices[candidates], centre))
    regressor = scipy.sparse.csr_matrix(
        (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(5, len(vertices)),
    )
    regressor.eliminate_zeros()
    return regressor


# ---------------------------------------------------------------------------------------
# Displacement fields: (N, 3) design-frame points in, (N, 3) displacements (metres) out.
# ---------------------------------------------------------------------------------------


def _kernel(points, centre, support):
    """(N,) smooth compact weight: 1 at ``centre``, 0 outside the ellipsoid ``support``."""
    local = (points - centre) / support
    return np.clip(1.0 - np.einsum("ij,ij->i", local, local), 0.0, None) ** 3


def _side_sign(x):
    """(N,) smooth sign of x (+1 on the subject's left), for mirrored displacements."""
    return np.tanh(x / 0.003)


def _paired_field(centre, support, vector):
    """Mirror-symmetric pair of bumps: ``vector`` around ``centre`` (left side) and the
    mirror image on the right."""
    centre, support, vector = (np.asarray(a, dtype=np.float64) for a in (centre, support, vector))

    def field(points):
        displacement = _kernel(_mirror_x(points), centre, support)[:, None] * vector
        displacement[:, 0] *= _side_sign(points[:, 0])
        return displacement

    return field


def _single_field(centre, support, vector):
    """One bump moving the points around ``centre`` by ``vector`` (no mirror image)."""
    centre, support, vector = (np.asarray(a, dtype=np.float64) for a in (centre, support, vector))
    return lambda points: _kernel(points, centre, support)[:, None] * vector


def _linear_field(matrix, origin, mask=None):
    """Linear field (points - origin) @ matrix.T, optionally faded by ``mask(points)``."""
    matrix, origin = np.asarray(matrix, dtype=np.float64), np.asarray(origin, dtype=np.float64)

    def field(points):
        displacement = (points - origin) @ matrix.T
        if mask is not None:
            displacement *= mask(points)[:, None]
        return displacement

    return field


def _field_on_mesh(field, vertices, parts):
    """(V, 3) displacements of ``field`` on the mesh; each eyeball gets the field's affine
    approximation at its centre, so it moves and scales without denting."""
    displacement = field(vertices)
    step = 1e-3
    probes = np.vstack([np.zeros(3), step * np.eye(3), -step * np.eye(3)])
    for eye, centre in parts.eyes():
        values = field(centre + probes)
        jacobian = ((values[1:4] - values[4:7]) / (2.0 * step)).T
        displacement[eye] = values[0] + (vertices[eye] - centre) @ jacobian.T
    return displacement


# ---------------------------------------------------------------------------------------
# Identity basis.
# ---------------------------------------------------------------------------------------

_HEAD_CENTRE = np.array([0.0, -0.010, 0.0])
_IDENTITY_EAR = np.array([0.078, 0.0, -0.022])
_IDENTITY_EAR_SUPPORT = np.array([0.02, 0.045, 0.035])


def _neck_mask(points):
    return _smoothstep((-0.095 - points[:, 1]) / 0.025)


def _ear_size(points):
    """Both ears grow about their centres by 8 % of their size."""
    folded = _mirror_x(points)
    local = folded - _IDENTITY_EAR
    local[:, 0] *= _side_sign(points[:, 0])
    return _kernel(folded, _IDENTITY_EAR, _IDENTITY_EAR_SUPPORT)[:, None] * local * 0.08


def _nose_tip_size(points):
    """The nose tip grows about its centre."""
    centre = np.array([0.0, -0.017, 0.108])
    return _kernel(points, centre, np.array([0.013, 0.013, 0.015]))[:, None] * (points - centre) * 0.15


def _lower_face_drop(points):
    """Everything below the nose moves down by up to 3 mm (a longer lower face)."""
    displacement = np.zeros_like(points)
    displacement[:, 1] = -0.003 * _smoothstep((-0.02 - points[:, 1]) / 0.085)
    return displacement


def _face_twist(points):
    """The left half of the face comes forward, the right goes back (asymmetry)."""
    displacement = np.zeros_like(points)
    face = _kernel(points, np.array([0.0, -0.02, 0.07]), np.array([0.09, 0.1, 0.08]))
    displacement[:, 2] = 0.03 * points[:, 0] * face
    return displacement


def _eye_height_asymmetry(points):
    """The left eye region up, the right down, by 1 mm."""
    both_up = _paired_field(_EYE_CENTRE, [0.022, 0.022, 0.03], [0.0, 0.001, 0.0])(points)
    return both_up * _side_sign(points[:, 0])[:, None]


def _designed_identity_fields():
    """Anatomical variations, each displacement field at one standard deviation."""
    axes = np.eye(3)
    eye_support = [0.022, 0.022, 0.030]
    return [
        # Overall size, width, height, depth, lower-face length.
        _linear_field(0.028 * axes, _HEAD_CENTRE),
        _linear_field(0.020 * np.diag([1.0, 0.0, 0.0]), _HEAD_CENTRE),
        _linear_field(0.020 * np.diag([0.0, 1.0, 0.0]), _HEAD_CENTRE),
        _linear_field(0.020 * np.diag([0.0, 0.0, 1.0]), _HEAD_CENTRE),
        _lower_face_drop,
        # Jaw width, chin projection, height and width.
        _paired_field([0.052, -0.075, 0.0], [0.03, 0.035, 0.04], [0.003, 0.0, 0.0]),
        _single_field([0.0, -0.09, 0.09], [0.03, 0.03, 0.035], [0.0, 0.0, 0.003]),
        _single_field([0.0, -0.10, 0.08], [0.03, 0.025, 0.035], [0.0, -0.0025, 0.0]),
        _paired_field([0.012, -0.092, 0.085], [0.02, 0.02, 0.025], [0.0015, 0.0, 0.0]),
        # Nose projection, length, width, bridge height, tip size, bridge width.
        _single_field([0.0, -0.015, 0.112], [0.016, 0.025, 0.025], [0.0, 0.0, 0.003]),
        _single_field([0.0, -0.020, 0.110], [0.016, 0.018, 0.025], [0.0, -0.0025, 0.0]),
        _paired_field([0.013, -0.022, 0.100], [0.011, 0.012, 0.014], [0.0018, 0.0, 0.0]),
        _single_field([0.0, 0.002, 0.100], [0.009, 0.020, 0.020], [0.0, 0.0, 0.002]),
        _nose_tip_size,
        _paired_field([0.008, 0.005, 0.095], [0.008, 0.020, 0.015], [0.0012, 0.0, 0.0]),
        # Cheekbones, brow ridge, forehead slope, cranium height, occiput, cranium width.
        _paired_field([0.047, -0.006, 0.064], [0.025, 0.020, 0.030], [0.0018, 0.0005, 0.0018]),
        _paired_field([0.030, 0.030, 0.090], [0.030, 0.015, 0.025], [0.0, 0.0, 0.002]),
        _single_field([0.0, 0.075, 0.080], [0.07, 0.045, 0.05], [0.0, 0.0, 0.004]),
        _single_field([0.0, 0.120, 0.0], [0.10, 0.07, 0.12], [0.0, 0.005, 0.0]),
        _single_field([0.0, 0.020, -0.100], [0.08, 0.08, 0.06], [0.0, 0.0, -0.005]),
        _paired_field([0.070, 0.050, -0.010], [0.04, 0.06, 0.08], [0.004, 0.0, 0.0]),
        # Eye spacing, height and depth.
        _paired_field(_EYE_CENTRE, eye_support, [0.0015, 0.0, 0.0]),
        _paired_field(_EYE_CENTRE, eye_support, [0.0, 0.0015, 0.0]),
        _paired_field(_EYE_CENTRE, eye_support, [0.0, 0.0, 0.0015]),
        # Upper and lower lip fullness, mouth width and height.
        _single_field([0.0, -0.046, 0.100], [0.028, 0.011, 0.016], [0.0, 0.0, 0.0015]),
        _single_field([0.0, -0.060, 0.098], [0.026, 0.011, 0.016], [0.0, 0.0, 0.0015]),
        _paired_field([0.024, -0.053, 0.088], [0.015, 0.015, 0.020], [0.002, 0.0, 0.0]),
        _single_field([0.0, -0.052, 0.090], [0.040, 0.022, 0.040], [0.0, 0.002, 0.0]),
        # Ear protrusion, size and height.
        _paired_field(_IDENTITY_EAR, _IDENTITY_EAR_SUPPORT, [0.003, 0.0, 0.0]),
        _ear_size,
        _paired_field(_IDENTITY_EAR, _IDENTITY_EAR_SUPPORT, [0.0, 0.003, 0.0]),
        # Neck width and depth.
        _linear_field(0.05 * np.diag([1.0, 0.0, 0.0]), _HEAD_CENTRE, _neck_mask),
        _linear_field(0.05 * np.diag([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -0.01]), _neck_mask),
        # Cheek fullness, midface projection, temples, forehead height, jaw angle height.
        _paired_field([0.050, -0.045, 0.050], [0.025, 0.030, 0.035], [0.003, 0.0, 0.001]),
        _single_field([0.0, -0.010, 0.090], [0.05, 0.05, 0.04], [0.0, 0.0, 0.003]),
        _paired_field([0.065, 0.035, 0.040], [0.020, 0.030, 0.035], [0.002, 0.0, 0.0]),
        _single_field([0.0, 0.060, 0.070], [0.07, 0.05, 0.06], [0.0, 0.003, 0.0]),
        _paired_field([0.050, -0.080, 0.0], [0.03, 0.03, 0.04], [0.0, -0.003, 0.0]),
        # Small asymmetries: nose deviation, chin shift, one ear, a face twist, eye
        # heights, cranium shift.
        _single_field([0.0, -0.010, 0.105], [0.015, 0.030, 0.025], [0.0012, 0.0, 0.0]),
        _single_field([0.0, -0.090, 0.080], [0.03, 0.03, 0.04], [0.0015, 0.0, 0.0]),
        _single_field(_IDENTITY_EAR, _IDENTITY_EAR_SUPPORT, [0.0015, 0.0, 0.0]),
        _face_twist,
        _eye_height_asymmetry,
        _single_field([0.0, 0.080, -0.030], [0.09, 0.08, 0.10], [0.002, 0.0, 0.0]),
    ]


def _random_identity_fields(head_vertices, head_normals, rng, count):
    """``count`` smooth random bumps along the surface normal (85 % mirror pairs), with
    amplitudes falling from 1.5 mm."""
    eligible = np.flatnonzero(head_vertices[:, 1] > -0.140)
    fields = []
    for index in range(count):
        vertex = rng.choice(eligible)
        support = np.full(3, rng.uniform(0.015, 0.035))
        centre, direction = head_vertices[vertex], head_normals[vertex] * 0.0015 * 0.97**index
        if rng.random() < 0.85:
            to_left = np.array([1.0 if centre[0] >= 0 else -1.0, 1.0, 1.0])
            fields.append(_paired_field(centre * to_left, support, direction * to_left))
        else:
            fields.append(_single_field(centre, support, 0.6 * direction))
    return fields


def _identity_basis(vertices, faces, parts, rng, num_shape):
    """(V, 3, num_shape) float64 orthogonal identity components of decreasing variance.

    The designed and random fields (each at one standard deviation, more of them than
    ``num_shape``) span the identity distribution; an SVD turns them into principal
    components scaled by their standard deviations, so N(0, 1) coefficients reproduce it.
    """
    head_vertices = vertices[parts.head]
    head_faces = faces[faces.max(axis=1) < parts.head.stop]
    head_normals = trimesh.Trimesh(head_vertices, head_faces, process=False).vertex_normals
    fields = _designed_identity_fields()
    fields += _random_identity_fields(head_vertices, head_normals, rng, max(num_shape - len(fields), 0) + 20)
    raw = np.stack([_field_on_mesh(field, vertices, parts).reshape(-1) for field in fields], axis=1)
    left, singular, _ = np.linalg.svd(raw, full_matrices=False)
    components = left[:, :num_shape] * singular[:num_shape]
    # SVD signs are arbitrary: make each component's largest entry positive.
    flip = np.sign(components[np.argmax(np.abs(components), axis=0), np.arange(components.shape[1])])
    return (components * flip).reshape(len(vertices), 3, -1)


# ---------------------------------------------------------------------------------------
# Expression basis: ARKit-style names, weight 1 = the full expression.
# ---------------------------------------------------------------------------------------

_MOUTH_CORNER = np.array([0.0240, -0.0530, 0.0880])
_MOUTH_CENTRE = np.array([0.0, -0.0520, 0.0980])
_UPPER_LIP = np.array([0.0, -0.0465, 0.1010])
_LOWER_LIP = np.array([0.0, -0.0600, 0.0990])


def _lid_rotation(vertices, centre, closure, upper):
    """(V, 3) displacement turning one eyelid about the eye's horizontal axis.

    At each lateral position the lid turns by ``closure`` times the angle the opening
    subtends there (zero at the corners, so the lids stay joined): ``closure`` = 1 brings
    the upper lid down onto the lower one, negative values open the eye further. ``upper``
    picks the upper lid (margin up to the lid crease) or the lower lid.
    """
    local = vertices - centre
    radius = _row_norm(local)
    lateral = np.clip(local[:, 0] * np.sign(centre[0]), -_FISSURE_HALF_WIDTH, _FISSURE_HALF_WIDTH)
    upper_margin, lower_margin = _fissure_lids(lateral)
    opening = np.arcsin(upper_margin / _LID_RADIUS) - np.arcsin(lower_margin / _LID_RADIUS)
    mid = 0.5 * (upper_margin + lower_margin)
    near_lid = _smoothstep((_LID_RADIUS + 0.011 - radius) / 0.009) * _smoothstep((local[:, 2] + 0.004) / 0.004)
    if upper:
        side = _smoothstep((local[:, 1] - mid) / 0.002 + 0.5) * _smoothstep((0.019 - local[:, 1]) / 0.010)
        theta = closure * opening * near_lid * side
    else:
        side = _smoothstep((mid - local[:, 1]) / 0.002 + 0.5) * _smoothstep((local[:, 1] + 0.013) / 0.006)
        theta = -closure * opening * near_lid * side
    # A positive angle about +x turns the front of the lid (z > 0) downwards.
    cos, sin = np.cos(theta), np.sin(theta)
    displacement = np.zeros_like(vertices)
    displacement[:, 1] = local[:, 1] * (cos - 1.0) - local[:, 2] * sin
    displacement[:, 2] = local[:, 1] * sin + local[:, 2] * (cos - 1.0)
    return displacement


def _expression_fields(vertices, parts, jaw_weight):
    """{name: (V, 3) displacement at weight 1}, names sorted; eyeballs never move."""
    jaw_side = _jaw_side(vertices)
    upper_side = 1.0 - jaw_side
    no_mirror = np.ones(3)
    above_eyes = _smoothstep((vertices[:, 1] - (_EYE_CENTRE[1] + 0.004)) / 0.008)
    fields = {}

    def bump(centre, support, vector, side=None):
        weight = _kernel(vertices, np.asarray(centre), np.asarray(support))
        if side is not None:
            weight = weight * side
        return weight[:, None] * np.asarray(vector)

    def sided(mirror, centre, support, vector, side=None):
        """``bump`` defined for the left side, mirrored to the right if ``mirror`` is."""
        return bump(np.asarray(centre) * mirror, support, np.asarray(vector) * mirror, side)

    def left_and_right(name_left, builder):
        """``name_left`` (subject's left, +x) from builder(no_mirror), ``..._R`` from
        builder(_MIRROR)."""
        fields[name_left] = builder(no_mirror)
        fields[name_left[:-1] + "R"] = builder(_MIRROR)

    def both_sides(builder):
        return builder(no_mirror) + builder(_MIRROR)

    left_and_right("browDown_L", lambda m: sided(
        m, [0.036, 0.031, 0.086], [0.032, 0.022, 0.035], [-0.0012, -0.0040, -0.0008], above_eyes))
    fields["browInnerUp"] = both_sides(lambda m: sided(
        m, [0.018, 0.031, 0.092], [0.024, 0.024, 0.035], [0.0, 0.0042, 0.0], above_eyes))
    left_and_right("browOuterUp_L", lambda m: sided(
        m, [0.052, 0.030, 0.076], [0.026, 0.024, 0.035], [0.0, 0.0040, 0.0], above_eyes))
    fields["cheekPuff"] = both_sides(lambda m: sided(
        m, [0.042, -0.045, 0.068], [0.032, 0.032, 0.034], [0.0055, 0.0, 0.0030]))
    left_and_right("cheekSquint_L", lambda m: sided(
        m, [0.042, -0.010, 0.072], [0.024, 0.020, 0.026], [0.0, 0.0030, 0.0010]))
    left_and_right("eyeBlink_L", lambda m: _lid_rotation(vertices, _EYE_CENTRE * m, 0.92, upper=True))
    left_and_right("eyeSquint_L", lambda m: _lid_rotation(vertices, _EYE_CENTRE * m, 0.30, upper=False) + sided(
        m, [0.040, -0.008, 0.072], [0.022, 0.016, 0.024], [0.0, 0.0015, 0.0005]))
    left_and_right("eyeWide_L", lambda m: _lid_rotation(vertices, _EYE_CENTRE * m, -0.25, upper=True))
    fields["jawForward"] = jaw_weight[:, None] * np.array([0.0, 0.0, 0.0045])
    left_and_right("mouthSmile_L", lambda m: (
        sided(m, _MOUTH_CORNER, [0.026, 0.024, 0.030], [0.0040, 0.0050, -0.0020])
        + sided(m, [0.036, -0.032, 0.076], [0.024, 0.022, 0.026], [0.0005, 0.0020, 0.0015])))
    left_and_right("mouthFrown_L", lambda m: sided(m, _MOUTH_CORNER, [0.024, 0.026, 0.030], [0.0010, -0.0050, 0.0]))
    left_and_right("mouthDimple_L", lambda m: sided(m, _MOUTH_CORNER, [0.022, 0.022, 0.028], [0.0020, 0.0, -0.0030]))
    left_and_right("mouthStretch_L", lambda m: sided(
        m, _MOUTH_CORNER, [0.028, 0.028, 0.030], [0.0040, -0.0030, -0.0010]))
    # Pressing moves the upper lip down and the lower lip up, within the slot's gap.
    left_and_right("mouthPress_L", lambda m: (
        sided(m, [0.012, -0.052, 0.098], [0.024, 0.016, 0.030], [0.0, -0.0012, 0.0], upper_side)
        + sided(m, [0.012, -0.052, 0.098], [0.024, 0.016, 0.030], [0.0, 0.0012, 0.0], jaw_side)))
    left_and_right("mouthUpperUp_L", lambda m: sided(
        m, [0.012, -0.046, 0.100], [0.022, 0.018, 0.030], [0.0, 0.0040, 0.0010], upper_side))
    left_and_right("mouthLowerDown_L", lambda m: sided(
        m, [0.012, -0.060, 0.099], [0.022, 0.018, 0.030], [0.0, -0.0040, 0.0], jaw_side))
    left_and_right("noseSneer_L", lambda m: sided(
        m, [0.012, -0.014, 0.096], [0.016, 0.022, 0.024], [0.0006, 0.0030, 0.0]))

    mouth_weight = _kernel(vertices, _MOUTH_CENTRE, np.array([0.045, 0.030, 0.040]))[:, None]
    pucker = np.zeros_like(vertices)
    pucker[:, 0] = -0.6 * vertices[:, 0]
    pucker[:, 2] = 0.0065
    fields["mouthPucker"] = mouth_weight * pucker
    funnel = np.zeros_like(vertices)
    funnel[:, 0] = -0.35 * vertices[:, 0]
    funnel[:, 1] = 0.0020 * upper_side - 0.0025 * jaw_side
    funnel[:, 2] = 0.0045
    fields["mouthFunnel"] = mouth_weight * funnel
    shift_weight = _kernel(vertices, _MOUTH_CENTRE, np.array([0.055, 0.035, 0.045]))[:, None]
    fields["mouthLeft"] = shift_weight * np.array([0.0050, 0.0, 0.0])
    fields["mouthRight"] = shift_weight * np.array([-0.0050, 0.0, 0.0])
    fields["mouthRollLower"] = bump(_LOWER_LIP, [0.032, 0.012, 0.022], [0.0, 0.0015, -0.0040], jaw_side)
    fields["mouthRollUpper"] = bump(_UPPER_LIP, [0.032, 0.012, 0.022], [0.0, -0.0015, -0.0040], upper_side)
    fields["mouthShrugLower"] = bump([0.0, -0.072, 0.095], [0.040, 0.034, 0.034], [0.0, 0.0030, 0.0020], jaw_side)
    fields["mouthShrugUpper"] = bump(_UPPER_LIP, [0.034, 0.018, 0.026], [0.0, 0.0020, 0.0015], upper_side)
    fields["mouthClose"] = (
        bump(_MOUTH_CENTRE, [0.030, 0.016, 0.030], [0.0, -0.0012, 0.0], upper_side)
        + bump(_MOUTH_CENTRE, [0.030, 0.016, 0.030], [0.0, 0.0012, 0.0], jaw_side)
    )
    for displacement in fields.values():
        for eye, _ in parts.eyes():
            displacement[eye] = 0.0
    return dict(sorted(fields.items()))


# ---------------------------------------------------------------------------------------
# Pose correctives.
# ---------------------------------------------------------------------------------------

_JAW_FEATURE_SIN = (9 + 7, 9 + 5)
"""Pose-feature entries of the jaw joint's (R - I) that carry sin(angle) of a rotation
about x: (2, 1) = +sin and (1, 2) = -sin (joint 2 -> features 9..17, row-major)."""


def _jaw_correctives(vertices, jaw_weight):
    """(V, 3, 36) float64 posedirs: zero except a jaw-opening corrective.

    Opening the jaw by an angle a about x adds sin(a) times a field that pulls the
    stretched cheek skin around the mouth corners inwards (up to 4 mm per radian) and the
    skin under the chin forwards (up to 2 mm per radian).
    """
    x, z = vertices[:, 0], vertices[:, 2]
    stretched = 4.0 * jaw_weight * (1.0 - jaw_weight)
    lateral = _smoothstep((np.abs(x) - 0.018) / 0.02) * _smoothstep((z - 0.02) / 0.03)
    field = np.zeros_like(vertices)
    field[:, 0] = -0.004 * _side_sign(x) * stretched * lateral
    under_chin = _kernel(vertices, np.array([0.0, -0.100, 0.060]), np.array([0.035, 0.025, 0.035]))
    field[:, 2] = 0.002 * under_chin * jaw_weight
    posedirs = np.zeros((len(vertices), 3, 36))
    plus, minus = _JAW_FEATURE_SIN
    posedirs[:, :, plus] = 0.5 * field
    posedirs[:, :, minus] = -0.5 * field
    return posedirs


# ---------------------------------------------------------------------------------------
# Albedo.
# ---------------------------------------------------------------------------------------

_SKIN_COLOUR = np.array([222.0, 174.0, 146.0])
_BROW_COLOUR = np.array([62.0, 46.0, 38.0])
_LIP_COLOUR = np.array([184.0, 88.0, 90.0])
_LASH_COLOUR = np.array([35.0, 26.0, 24.0])
_NOSTRIL_COLOUR = np.array([105.0, 62.0, 56.0])
_SOCKET_COLOUR = np.array([130.0, 72.0, 72.0])
_MOUTH_COLOUR = np.array([48.0, 20.0, 24.0])
_SCLERA_COLOUR = np.array([236.0, 232.0, 224.0])
_PUPIL_COLOUR = np.array([14.0, 12.0, 12.0])
_IRIS_COLOURS = np.array([[98.0, 66.0, 44.0], [122.0, 96.0, 58.0], [84.0, 112.0, 138.0], [92.0, 110.0, 76.0]])
"""Brown, hazel, blue, green; the seed picks one."""


def _brow_band(x):
    """Painted left brow at folded x: (N,) top and bottom y, and the fade at its ends."""
    arch = 0.0290 + 0.0055 * (1.0 - ((x - 0.041) / 0.026) ** 2)
    thickness = 0.0058 - 0.0026 * _smoothstep((x - 0.020) / 0.036)
    fade = _smoothstep((x - 0.0135) / 0.004) * _smoothstep((0.0640 - x) / 0.006)
    return arch + 0.0012, arch + 0.0012 - thickness, fade


def _lip_borders(x):
    """(N,) y of the upper (with a Cupid's bow) and lower vermilion borders at x; they
    meet at the mouth corners."""
    u = np.clip(np.abs(x) / _MOUTH_HALF_WIDTH, 0.0, 1.0)
    centre_y, _ = _slot_centre_and_gap(x)
    upper = (0.0072 * (1.0 - u * u) ** 0.65 + 0.0009 * np.exp(-(((u - 0.22) / 0.10) ** 2))
             - 0.0006 * np.exp(-((u / 0.07) ** 2)))
    lower = 0.0098 * (1.0 - u * u) ** 0.70
    return centre_y + upper, centre_y - lower


def _inside_band(value, low, high, softness):
    """(N,) soft indicator of low < value < high, edges ``softness`` wide."""
    return _smoothstep(np.minimum(value - low, high - value) / softness + 0.5)


def _mix(colour, target, alpha):
    return colour + alpha[:, None] * (np.asarray(target) - colour)


def _skin_variation(vertices, rng):
    """(V,) relative brightness variation of the skin: six random long waves."""
    frequencies = rng.normal(0.0, 1.0, (6, 3)) * (2.0 * np.pi / 0.12)
    phases = rng.uniform(0.0, 2.0 * np.pi, 6)
    return 0.025 * np.sin(vertices @ frequencies.T + phases).sum(axis=1) / np.sqrt(3.0)


def _paint_eyeballs(polar, iris):
    """(M, 3) float64 colours of eyeball vertices from their angle to the gaze axis."""
    radial = np.clip((polar - _PUPIL_ANGLE) / (_IRIS_ANGLE - _PUPIL_ANGLE), 0.0, 1.0)
    # The iris darkens towards the limbus.
    colours = np.where((polar < _IRIS_ANGLE)[:, None], iris * (1.05 - 0.35 * radial**3)[:, None], _SCLERA_COLOUR)
    colours[polar < _PUPIL_ANGLE] = _PUPIL_COLOUR
    return colours


def _paint_albedo(vertices, regions, parts, rng):
    """(V, 3) uint8 albedo of design-frame vertices: skin, brows, lips, lash lines,
    nostrils, mouth, eyes."""
    folded = _mirror_x(vertices)
    x, y, z = folded.T
    colour = _SKIN_COLOUR * rng.uniform(0.93, 1.04) * (1.0 + _skin_variation(vertices, rng))[:, None]
    cheeks = _kernel(folded, np.array([0.045, -0.025, 0.070]), np.array([0.030, 0.030, 0.040]))
    colour += cheeks[:, None] * np.array([6.0, -10.0, -8.0])

    top, bottom, fade = _brow_band(x)
    brows = _inside_band(y, bottom, top, 0.0012) * fade * _smoothstep((z - 0.055) / 0.01)
    colour = _mix(colour, _BROW_COLOUR, 0.92 * brows)

    upper_border, lower_border = _lip_borders(x)
    lips = (_inside_band(y, lower_border, upper_border, 0.0010) * _smoothstep((z - 0.082) / 0.004)
            * _smoothstep((_MOUTH_HALF_WIDTH + 0.0005 - x) / 0.001))
    colour = _mix(colour, _LIP_COLOUR, lips)

    local = folded - _EYE_CENTRE
    upper_lid, lower_lid = _fissure_lids(local[:, 0])
    near_eye = (_smoothstep((_LID_RADIUS + 0.003 - _row_norm(local)) / 0.002)
                * _smoothstep((0.0158 - np.abs(local[:, 0])) / 0.002))
    upper_lash = _inside_band(local[:, 1] - upper_lid, -0.0008, 0.0011, 0.0006) * near_eye
    lower_lash = _inside_band(local[:, 1] - lower_lid, -0.0007, 0.0004, 0.0005) * near_eye
    colour = _mix(colour, _LASH_COLOUR, 0.9 * upper_lash)
    colour = _mix(colour, _LASH_COLOUR, 0.35 * lower_lash)
    colour[_row_norm(local) < _EYE_RADIUS + _LID_GAP + 0.0006] = _SOCKET_COLOUR

    colour[_sd_ellipsoid(folded, _NOSTRIL_CENTRE, _NOSTRIL_RADII, _NOSTRIL_ROTATION) < 0.0008] = _NOSTRIL_COLOUR
    # The inner lips darken into the mouth.
    depth = _bend_to_arch(vertices)[:, 2] - (_STOMION[2] + _MOUTH_INTERIOR_DEPTH)
    inner_lips = _on_mouth_slot(vertices) & (regions != Region.EYE)
    colour = _mix(colour, _MOUTH_COLOUR, 0.8 * np.where(inner_lips, 1.0 - _smoothstep(depth / 0.004), 0.0))
    colour[regions == Region.MOUTH] = _MOUTH_COLOUR

    eye = ~np.isnan(parts.eye_polar)
    colour[eye] = _paint_eyeballs(parts.eye_polar[eye], _IRIS_COLOURS[rng.integers(len(_IRIS_COLOURS))])
    return np.clip(np.rint(colour), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------
# iBUG-68 landmark embedding.
# ---------------------------------------------------------------------------------------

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
    local = points - _EYE_CENTRE[:2]
    upper, lower = _fissure_lids(local[:, 0])
    kept = points.copy()
    kept[1:3, 1] = np.maximum(points[1:3, 1], _EYE_CENTRE[1] + upper[1:3] + _LANDMARK_NUDGE)
    kept[4:6, 1] = np.minimum(points[4:6, 1], _EYE_CENTRE[1] + lower[4:6] - _LANDMARK_NUDGE)
    return kept


def _off_the_slot(points, above, below):
    """Move the points at indices ``above`` (``below``) at least the nudge above (below)
    the mouth slot, so that their frontal rays hit the lip."""
    centre_y, half_gap = _slot_centre_and_gap(points[:, 0])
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
    offset = head[candidates, :2] - np.array([0.0, _EYE_CENTRE[1] - 0.002])
    angle = np.arctan2(offset[:, 1], offset[:, 0]) % (2.0 * np.pi)
    radius = np.linalg.norm(offset, axis=1)
    wanted = np.pi + np.arange(17) * np.pi / 16.0
    wanted[0], wanted[-1] = np.pi - 0.02, 2.0 * np.pi + 0.02
    difference = np.abs((angle[None, :] - wanted[:, None] + np.pi) % (2.0 * np.pi) - np.pi)
    score = np.where(difference < np.radians(3.0), radius[None, :], -np.inf)
    return candidates[np.argmax(score, axis=1)]


def _landmark_embedding(vertices, faces, regions, parts):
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


# ---------------------------------------------------------------------------------------
# The model.
# ---------------------------------------------------------------------------------------


def build_synthetic_head_model(seed: int = 0, num_shape: int = 100) -> MorphableModel:
    """Build the procedural head model in FLAME's format (see the module docstring).

    Args:
        seed: seeds the random identity components, the skin variation and the iris
            colour; the template, rig, expressions and landmarks do not depend on it.
        num_shape: number of identity components S (at least 1).

    Returns:
        A :class:`MorphableModel` in the FLAME frame (metres, x = 0 the symmetry plane,
        vertex centroid at the origin in y and z): v_template (V, 3) float64 with V about
        13.6k (head surface, then the left and the right eyeball), faces (F, 3) int64,
        shapedirs (V, 3, S + E) float64 (identity on an N(0, 1) scale, then E expression
        blendshapes at weight 1), posedirs (V, 3, 36) float64 (a jaw-opening corrective
        only), j_regressor (5, V) csr, weights (V, 5) float64, kintree_parents
        [-1, 0, 1, 1, 1], landmark_faces (68,) int64, landmark_bary (68, 3) float64,
        expression_names (E names, sorted), vertex_colors (V, 3) uint8, vertex_regions
        (V,) uint8. Jaw opening is a positive rotation about x (pose[6] > 0).
    """
    if num_shape < 1:
        raise ValueError(f"num_shape must be at least 1, got {num_shape}")
    rng = np.random.default_rng(seed)
    vertices, faces, parts = _assemble_mesh()
    regions = _vertex_regions(vertices, parts)
    jaw_weight = _jaw_weight(vertices, parts)
    expressions = _expression_fields(vertices, parts, jaw_weight)
    identity = _identity_basis(vertices, faces, parts, rng, num_shape)
    landmark_faces, landmark_bary = _landmark_embedding(vertices, faces, regions, parts)
    colours = _paint_albedo(vertices, regions, parts, rng)
    # Centre on the vertex centroid in y and z only, so x = 0 stays the symmetry plane.
    centroid = vertices.mean(axis=0) * np.array([0.0, 1.0, 1.0])
    return MorphableModel(
        v_template=vertices - centroid,
        faces=faces,
        shapedirs=np.concatenate([identity, np.stack(list(expressions.values()), axis=2)], axis=2),
        num_shape=num_shape,
        posedirs=_jaw_correctives(vertices, jaw_weight),
        j_regressor=_joint_regressor(vertices, regions, parts),
        weights=_skinning_weights(vertices, parts, jaw_weight),
        kintree_parents=np.array([-1, 0, 1, 1, 1], dtype=np.int64),
        landmark_faces=landmark_faces,
        landmark_bary=landmark_bary,
        expression_names=list(expressions),
        vertex_colors=colours,
        vertex_regions=regions,
    )
