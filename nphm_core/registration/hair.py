"""Hair and non-skin masks from the frontal render, carried back onto the scan.

The paper back-projects FaRL hair masks; FaRL's weights cannot be had here. Instead a
skin colour model is learnt per scan from the face MediaPipe found (cheeks and forehead,
inside its face oval, away from eyes, brows and lips), and every rendered pixel outside
the face oval whose colour is far from that skin model is hair or other non-skin
(clothing, caps). Scan vertices seen in the render take the mask of their pixel; vertices
the frontal camera does not see stay unmasked.
"""
from __future__ import annotations

import cv2
import numpy as np

from nphm_core.scans.render import Camera

FACE_OVAL = (
    10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400, 377, 152, 148,
    176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109,
)
"""MediaPipe face-mesh ids around the face oval, in order."""

SKIN_SAMPLES = (50, 280, 101, 330, 123, 352, 151, 9, 108, 337, 205, 425)
"""Cheek and forehead points of the face mesh: skin on almost every face."""


def skin_model(lab: np.ndarray, mediapipe_px: np.ndarray, radius: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Mean (3,) and inverse covariance (3, 3) of Lab colour around the skin sample points."""
    height, width = lab.shape[:2]
    samples = []
    for x, y in np.rint(mediapipe_px[list(SKIN_SAMPLES)]).astype(int):
        patch = lab[max(0, y - radius) : min(height, y + radius + 1), max(0, x - radius) : min(width, x + radius + 1)]
        samples.append(patch.reshape(-1, 3))
    colours = np.concatenate(samples).astype(np.float64)
    covariance = np.cov(colours.T) + np.eye(3) * 4.0  # floor: flat synthetic skin has tiny spread
    return colours.mean(axis=0), np.linalg.inv(covariance)


def hair_mask_2d(rgb: np.ndarray, depth: np.ndarray, mediapipe_px: np.ndarray, max_distance: float) -> np.ndarray:
    """(H, W) bool: rendered pixels outside the face oval whose colour is not skin.

    Args:
        rgb: (H, W, 3) uint8 render; depth: (H, W), 0 where empty.
        mediapipe_px: (468+, 2) MediaPipe points, pixels.
        max_distance: Mahalanobis distance in Lab beyond which a colour is not skin.
    """
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float64)
    mean, inverse = skin_model(lab, mediapipe_px)
    offset = lab - mean
    distance = np.sqrt(np.einsum("hwi,ij,hwj->hw", offset, inverse, offset))
    oval = np.zeros(depth.shape, np.uint8)
    cv2.fillPoly(oval, [np.rint(mediapipe_px[list(FACE_OVAL)]).astype(np.int32)], 1)
    mask = (depth > 0) & (oval == 0) & (distance > max_distance)
    # Remove speckle; hair comes in regions.
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8)) > 0
    return mask


def vertices_under_mask(vertices: np.ndarray, camera: Camera, depth: np.ndarray, mask: np.ndarray, tolerance: float) -> np.ndarray:
    """(N,) bool: vertices the camera sees (depth within ``tolerance``) on a masked pixel."""
    pixels, z = camera.project(vertices)
    columns, rows = np.rint(pixels[:, 0]).astype(int), np.rint(pixels[:, 1]).astype(int)
    inside = (columns >= 0) & (columns < camera.width) & (rows >= 0) & (rows < camera.height)
    result = np.zeros(len(vertices), dtype=bool)
    index = np.flatnonzero(inside)
    seen = np.abs(depth[rows[index], columns[index]] - z[index]) < tolerance
    result[index[seen]] = mask[rows[index[seen]], columns[index[seen]]]
    return result
