"""The expression basis: ARKit-style blendshapes, weight 1 the full expression (metres)."""
from __future__ import annotations

import numpy as np

from nphm_core.sources.synthetic_head.design import (
    EYE_CENTRE,
    FISSURE_HALF_WIDTH,
    LID_RADIUS,
    MIRROR,
    fissure_lids,
    row_norm,
    smoothstep,
)
from nphm_core.sources.synthetic_head.identity_basis import kernel
from nphm_core.sources.synthetic_head.surface import HeadParts, jaw_side_of

# Expression basis: ARKit-style names, weight 1 = the full expression.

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
    radius = row_norm(local)
    lateral = np.clip(local[:, 0] * np.sign(centre[0]), -FISSURE_HALF_WIDTH, FISSURE_HALF_WIDTH)
    upper_margin, lower_margin = fissure_lids(lateral)
    opening = np.arcsin(upper_margin / LID_RADIUS) - np.arcsin(lower_margin / LID_RADIUS)
    mid = 0.5 * (upper_margin + lower_margin)
    near_lid = smoothstep((LID_RADIUS + 0.011 - radius) / 0.009) * smoothstep((local[:, 2] + 0.004) / 0.004)
    if upper:
        side = smoothstep((local[:, 1] - mid) / 0.002 + 0.5) * smoothstep((0.019 - local[:, 1]) / 0.010)
        theta = closure * opening * near_lid * side
    else:
        side = smoothstep((mid - local[:, 1]) / 0.002 + 0.5) * smoothstep((local[:, 1] + 0.013) / 0.006)
        theta = -closure * opening * near_lid * side
    # A positive angle about +x turns the front of the lid (z > 0) downwards.
    cos, sin = np.cos(theta), np.sin(theta)
    displacement = np.zeros_like(vertices)
    displacement[:, 1] = local[:, 1] * (cos - 1.0) - local[:, 2] * sin
    displacement[:, 2] = local[:, 1] * sin + local[:, 2] * (cos - 1.0)
    return displacement


def expression_fields(vertices: np.ndarray, parts: HeadParts, jaw_weight: np.ndarray) -> dict[str, np.ndarray]:
    """{name: (V, 3) displacement at weight 1}, names sorted; eyeballs never move."""
    jaw_side = jaw_side_of(vertices)
    upper_side = 1.0 - jaw_side
    no_mirror = np.ones(3)
    above_eyes = smoothstep((vertices[:, 1] - (EYE_CENTRE[1] + 0.004)) / 0.008)
    fields = {}

    def bump(centre, support, vector, side=None):
        weight = kernel(vertices, np.asarray(centre), np.asarray(support))
        if side is not None:
            weight = weight * side
        return weight[:, None] * np.asarray(vector)

    def sided(mirror, centre, support, vector, side=None):
        """``bump`` defined for the left side, mirrored to the right if ``mirror`` is."""
        return bump(np.asarray(centre) * mirror, support, np.asarray(vector) * mirror, side)

    def left_and_right(name_left, builder):
        """``name_left`` (subject's left, +x) from builder(no_mirror), ``..._R`` from
        builder(MIRROR)."""
        fields[name_left] = builder(no_mirror)
        fields[name_left[:-1] + "R"] = builder(MIRROR)

    def both_sides(builder):
        return builder(no_mirror) + builder(MIRROR)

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
    left_and_right("eyeBlink_L", lambda m: _lid_rotation(vertices, EYE_CENTRE * m, 0.92, upper=True))
    left_and_right("eyeSquint_L", lambda m: _lid_rotation(vertices, EYE_CENTRE * m, 0.30, upper=False) + sided(
        m, [0.040, -0.008, 0.072], [0.022, 0.016, 0.024], [0.0, 0.0015, 0.0005]))
    left_and_right("eyeWide_L", lambda m: _lid_rotation(vertices, EYE_CENTRE * m, -0.25, upper=True))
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

    mouth_weight = kernel(vertices, _MOUTH_CENTRE, np.array([0.045, 0.030, 0.040]))[:, None]
    pucker = np.zeros_like(vertices)
    pucker[:, 0] = -0.6 * vertices[:, 0]
    pucker[:, 2] = 0.0065
    fields["mouthPucker"] = mouth_weight * pucker
    funnel = np.zeros_like(vertices)
    funnel[:, 0] = -0.35 * vertices[:, 0]
    funnel[:, 1] = 0.0020 * upper_side - 0.0025 * jaw_side
    funnel[:, 2] = 0.0045
    fields["mouthFunnel"] = mouth_weight * funnel
    shift_weight = kernel(vertices, _MOUTH_CENTRE, np.array([0.055, 0.035, 0.045]))[:, None]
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
