"""Paint a plausible albedo on a head mesh from its iBUG-68 landmarks (for uncoloured models).

Features are painted in the frontal (x, y) projection of the template, limited to the
front of the face, so that brows, eyes and lips sit where a landmark detector expects
them. Frame: FLAME, metres.
"""
from __future__ import annotations

import numpy as np
from matplotlib.path import Path as Polygon

from nphm_core.geometry.noise import fourier_noise
from nphm_core.scans.morphable import Region
from nphm_core.sources import palette


def _segment_distance(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """(N,) distance of (N, 2) points to a (K, 2) open polyline."""
    starts, ends = polyline[:-1], polyline[1:]
    direction = ends - starts
    length2 = np.maximum((direction**2).sum(axis=1), 1e-12)
    along = np.clip(((points[:, None, :] - starts[None]) * direction[None]).sum(-1) / length2, 0.0, 1.0)
    closest = starts[None] + along[..., None] * direction[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1).min(axis=1)


def paint_albedo(
    vertices: np.ndarray, landmarks: np.ndarray, regions: np.ndarray | None, seed: int = 0
) -> np.ndarray:
    """Albedo of a head from its geometry and landmarks.

    Args:
        vertices: (V, 3) float64 template, FLAME frame, metres.
        landmarks: (68, 3) float64 iBUG-68 landmarks of that template.
        regions: (V,) uint8 :class:`Region` codes, or None.
        seed: skin texture seed.

    Returns:
        (V, 3) uint8 RGB.
    """
    xy = vertices[:, :2]
    front_z = landmarks[17:48, 2].min() - 0.025
    front = vertices[:, 2] > front_z
    rng = np.random.default_rng(seed)
    color = palette.SKIN[None] * (1.0 + 0.04 * fourier_noise(vertices, (0.03, 0.01), rng))[:, None]

    def paint(mask: np.ndarray, rgb: np.ndarray) -> None:
        color[mask & front] = rgb

    if regions is not None:
        # Sockets first, so the painted eye (sclera, iris) lands on top of them.
        color[regions == Region.EYE] = palette.EYE_SHADOW

    for brow in (landmarks[17:22, :2], landmarks[22:27, :2]):
        # A band ~8 mm tall centred just below the iBUG brow line.
        paint(_segment_distance(xy, brow - [0.0, 0.001]) < 0.004, palette.BROW)
    paint(Polygon(landmarks[48:60, :2]).contains_points(xy), palette.LIP)
    for eye in (landmarks[36:42, :2], landmarks[42:48, :2]):
        outline = Polygon(eye)
        inside = outline.contains_points(xy)
        closed_loop = np.concatenate([eye, eye[:1]])
        paint(_segment_distance(xy, closed_loop) < 0.0009, palette.LASH)
        paint(inside, palette.SCLERA)
        centre = eye.mean(axis=0)
        radius = np.linalg.norm(xy - centre, axis=1)
        paint(inside & (radius < 0.0055), palette.IRISES[2])
        paint(inside & (radius < 0.0022), palette.PUPIL)
    for nostril in (landmarks[32, :2], landmarks[34, :2]):
        near = np.linalg.norm(xy - (nostril + [0.0, 0.002]), axis=1) < 0.0035
        color[near & (vertices[:, 2] > front_z) & (vertices[:, 2] < landmarks[30, 2] - 0.008)] *= 0.55
    if regions is not None:
        color[regions == Region.MOUTH] = palette.MOUTH
    return np.clip(color, 0, 255).astype(np.uint8)
