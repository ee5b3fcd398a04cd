"""Small image helpers for the PNG previews every stage writes."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from nphm_core.atomic import atomic_path


def save_png(path: Path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB image as PNG (atomically)."""
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: cannot write PNG")


def depth_to_rgb(depth: np.ndarray) -> np.ndarray:
    """Colour-map an (H, W) depth map (0 = empty) to (H, W, 3) uint8, near = bright."""
    valid = depth > 0
    out = np.zeros((*depth.shape, 3), dtype=np.uint8)
    if valid.any():
        low, high = np.percentile(depth[valid], [1, 99])
        scaled = np.clip((high - depth) / max(high - low, 1e-9), 0, 1)
        coloured = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[..., ::-1]
        out[valid] = coloured[valid]
    return out


def side_by_side(*images: np.ndarray) -> np.ndarray:
    """Concatenate images horizontally, padding to the tallest."""
    height = max(image.shape[0] for image in images)
    padded = [np.pad(image, ((0, height - image.shape[0]), (0, 0), (0, 0))) for image in images]
    return np.concatenate(padded, axis=1)


def draw_points(rgb: np.ndarray, pixels: np.ndarray, colour: tuple[int, int, int], radius: int = 3) -> np.ndarray:
    """Copy of ``rgb`` with a filled circle at each finite (N, 2) pixel position."""
    out = np.ascontiguousarray(rgb.copy())
    for x, y in pixels[np.isfinite(pixels).all(axis=1)]:
        cv2.circle(out, (int(round(x)), int(round(y))), radius, colour, -1, lineType=cv2.LINE_AA)
    return out
