"""The procedural head's albedo: skin, brows, lips, lashes, eyes, mouth interior (RGB)."""
from __future__ import annotations

import numpy as np

from nphm_core.scans.morphable import Region
from nphm_core.sources import palette
from nphm_core.sources.synthetic_head.design import (
    EYE_CENTRE,
    EYE_RADIUS,
    LID_GAP,
    LID_RADIUS,
    MOUTH_HALF_WIDTH,
    MOUTH_INTERIOR_DEPTH,
    NOSTRIL_CENTRE,
    NOSTRIL_RADII,
    NOSTRIL_ROTATION,
    STOMION,
    bend_to_arch,
    fissure_lids,
    mirror_x,
    row_norm,
    slot_centre_and_gap,
    smoothstep,
)
from nphm_core.sources.synthetic_head.identity_basis import kernel
from nphm_core.sources.synthetic_head.sdf import sd_ellipsoid
from nphm_core.sources.synthetic_head.surface import IRIS_ANGLE, PUPIL_ANGLE, HeadParts, on_mouth_slot


def _brow_band(x):
    """Painted left brow at folded x: (N,) top and bottom y, and the fade at its ends."""
    arch = 0.0290 + 0.0055 * (1.0 - ((x - 0.041) / 0.026) ** 2)
    thickness = 0.0058 - 0.0026 * smoothstep((x - 0.020) / 0.036)
    fade = smoothstep((x - 0.0135) / 0.004) * smoothstep((0.0640 - x) / 0.006)
    return arch + 0.0012, arch + 0.0012 - thickness, fade


def _lip_borders(x):
    """(N,) y of the upper (with a Cupid's bow) and lower vermilion borders at x; they
    meet at the mouth corners."""
    u = np.clip(np.abs(x) / MOUTH_HALF_WIDTH, 0.0, 1.0)
    centre_y, _ = slot_centre_and_gap(x)
    upper = (0.0072 * (1.0 - u * u) ** 0.65 + 0.0009 * np.exp(-(((u - 0.22) / 0.10) ** 2))
             - 0.0006 * np.exp(-((u / 0.07) ** 2)))
    lower = 0.0098 * (1.0 - u * u) ** 0.70
    return centre_y + upper, centre_y - lower


def _inside_band(value, low, high, softness):
    """(N,) soft indicator of low < value < high, edges ``softness`` wide."""
    return smoothstep(np.minimum(value - low, high - value) / softness + 0.5)


def _mix(colour, target, alpha):
    return colour + alpha[:, None] * (np.asarray(target) - colour)


def _skin_variation(vertices, rng):
    """(V,) relative brightness variation of the skin: six random long waves."""
    frequencies = rng.normal(0.0, 1.0, (6, 3)) * (2.0 * np.pi / 0.12)
    phases = rng.uniform(0.0, 2.0 * np.pi, 6)
    return 0.025 * np.sin(vertices @ frequencies.T + phases).sum(axis=1) / np.sqrt(3.0)


def _paint_eyeballs(polar, iris):
    """(M, 3) float64 colours of eyeball vertices from their angle to the gaze axis."""
    radial = np.clip((polar - PUPIL_ANGLE) / (IRIS_ANGLE - PUPIL_ANGLE), 0.0, 1.0)
    # The iris darkens towards the limbus.
    colours = np.where((polar < IRIS_ANGLE)[:, None], iris * (1.05 - 0.35 * radial**3)[:, None], palette.SCLERA)
    colours[polar < PUPIL_ANGLE] = palette.PUPIL
    return colours


def paint_albedo(vertices: np.ndarray, regions: np.ndarray, parts: HeadParts, rng: np.random.Generator) -> np.ndarray:
    """(V, 3) uint8 albedo of design-frame vertices: skin, brows, lips, lash lines,
    nostrils, mouth, eyes."""
    folded = mirror_x(vertices)
    x, y, z = folded.T
    colour = palette.SKIN * rng.uniform(0.93, 1.04) * (1.0 + _skin_variation(vertices, rng))[:, None]
    cheeks = kernel(folded, np.array([0.045, -0.025, 0.070]), np.array([0.030, 0.030, 0.040]))
    colour += cheeks[:, None] * np.array([6.0, -10.0, -8.0])

    top, bottom, fade = _brow_band(x)
    brows = _inside_band(y, bottom, top, 0.0012) * fade * smoothstep((z - 0.055) / 0.01)
    colour = _mix(colour, palette.BROW, 0.92 * brows)

    upper_border, lower_border = _lip_borders(x)
    lips = (_inside_band(y, lower_border, upper_border, 0.0010) * smoothstep((z - 0.082) / 0.004)
            * smoothstep((MOUTH_HALF_WIDTH + 0.0005 - x) / 0.001))
    colour = _mix(colour, palette.LIP, lips)

    local = folded - EYE_CENTRE
    upper_lid, lower_lid = fissure_lids(local[:, 0])
    near_eye = (smoothstep((LID_RADIUS + 0.003 - row_norm(local)) / 0.002)
                * smoothstep((0.0158 - np.abs(local[:, 0])) / 0.002))
    upper_lash = _inside_band(local[:, 1] - upper_lid, -0.0008, 0.0011, 0.0006) * near_eye
    lower_lash = _inside_band(local[:, 1] - lower_lid, -0.0007, 0.0004, 0.0005) * near_eye
    colour = _mix(colour, palette.LASH, 0.9 * upper_lash)
    colour = _mix(colour, palette.LASH, 0.35 * lower_lash)
    colour[row_norm(local) < EYE_RADIUS + LID_GAP + 0.0006] = palette.LID_GAP

    colour[sd_ellipsoid(folded, NOSTRIL_CENTRE, NOSTRIL_RADII, NOSTRIL_ROTATION) < 0.0008] = palette.NOSTRIL
    # The inner lips darken into the mouth.
    depth = bend_to_arch(vertices)[:, 2] - (STOMION[2] + MOUTH_INTERIOR_DEPTH)
    inner_lips = on_mouth_slot(vertices) & (regions != Region.EYE)
    colour = _mix(colour, palette.MOUTH, 0.8 * np.where(inner_lips, 1.0 - smoothstep(depth / 0.004), 0.0))
    colour[regions == Region.MOUTH] = palette.MOUTH

    eye = ~np.isnan(parts.eye_polar)
    colour[eye] = _paint_eyeballs(parts.eye_polar[eye], palette.IRISES[rng.integers(len(palette.IRISES))])
    return np.clip(np.rint(colour), 0, 255).astype(np.uint8)


