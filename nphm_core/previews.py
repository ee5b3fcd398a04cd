"""Small image helpers for the PNG previews every stage writes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from nphm_core.atomic import atomic_path
from nphm_core.params import RenderParams
from nphm_core.render import Camera, frontal_camera, render_scan
from nphm_core.scan_io import Scan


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


def render_mesh(vertices: np.ndarray, faces: np.ndarray, size: int = 256, camera: Camera | None = None) -> np.ndarray:
    """(size, size, 3) uint8 grey Lambert render of a mesh from the front (+z, canonical
    frame), framed on the mesh itself unless a ``camera`` (of that size) is given."""
    if len(faces) == 0:
        return np.zeros((size, size, 3), dtype=np.uint8)
    camera = camera or frontal_camera(vertices, RenderParams(width=size, height=size))
    return render_scan(Scan(vertices=vertices, faces=faces), camera, shading=1.0).rgb


def grid(images: list[np.ndarray], columns: int) -> np.ndarray:
    """Tile equally sized (H, W, 3) images row by row, padding the last row with black."""
    blank = np.zeros_like(images[0])
    rows = [
        side_by_side(*(images[i : i + columns] + [blank] * (columns - len(images[i : i + columns]))))
        for i in range(0, len(images), columns)
    ]
    return np.concatenate(rows, axis=0)


def splat_points(points: np.ndarray, camera: Camera, colour: tuple[int, int, int] = (230, 120, 40)) -> np.ndarray:
    """(H, W, 3) uint8 image of (N, 3) points seen by ``camera``, one 2x2 dot each, nearer
    points brighter."""
    image = np.full((camera.height, camera.width, 3), 30, dtype=np.uint8)
    pixels, depth = camera.project(points)
    inside = np.isfinite(pixels).all(axis=1)
    pixels, depth = np.round(pixels[inside]).astype(int), depth[inside]
    if not len(depth):
        return image
    shade = 1.0 - 0.6 * (depth - depth.min()) / max(float(np.ptp(depth)), 1e-9)
    order = np.argsort(-depth)  # far first, near overwrite
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        x = np.clip(pixels[order, 0] + dx, 0, camera.width - 1)
        y = np.clip(pixels[order, 1] + dy, 0, camera.height - 1)
        image[y, x] = (np.asarray(colour)[None] * shade[order, None]).astype(np.uint8)
    return image
