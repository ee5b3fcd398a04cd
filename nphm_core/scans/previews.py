"""Small image helpers for the PNG previews every stage writes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from nphm_core.pipeline.atomic import atomic_path
from nphm_core.scans.render import Camera, RenderParams, frontal_camera, render_scan
from nphm_core.scans.scan_io import Scan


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


def label(image: np.ndarray, text: str) -> np.ndarray:
    """Copy of an (H, W, 3) uint8 image with ``text`` in its top-left corner (white on a
    dark outline, readable on any background). Text wider than the image is set smaller,
    then shortened in the middle (names differ at their ends, figures come last)."""
    out = np.ascontiguousarray(image.copy())
    room = image.shape[1] - 12
    scale = max(0.4, min(0.7, image.shape[1] / 400))
    width = lambda words, size: cv2.getTextSize(words, cv2.FONT_HERSHEY_SIMPLEX, size, 1)[0][0]  # noqa: E731
    scale = max(0.3, min(scale, scale * room / max(width(text, scale), 1)))
    cut = 0
    shown = text
    while width(shown, scale) > room and cut < len(text) - 2:
        cut += 1
        keep = len(text) - cut
        shown = text[: keep // 2] + ".." + text[len(text) - (keep - keep // 2) :]
    for colour, thickness in (((0, 0, 0), 4), ((255, 255, 255), 1)):
        cv2.putText(out, shown, (6, int(22 * scale / 0.7)), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness, cv2.LINE_AA)
    return out


def side_by_side(*images: np.ndarray, labels: list[str] | None = None) -> np.ndarray:
    """Concatenate images horizontally, padding to the tallest; ``labels`` names each one."""
    if labels is not None:
        images = tuple(label(image, text) for image, text in zip(images, labels, strict=True))
    height = max(image.shape[0] for image in images)
    padded = [np.pad(image, ((0, height - image.shape[0]), (0, 0), (0, 0))) for image in images]
    return np.concatenate(padded, axis=1)


def distance_colours(distance_mm: np.ndarray, max_mm: float) -> np.ndarray:
    """(N, 3) uint8 RGB heat-map colours of (N,) distances in mm: blue 0 to red ``max_mm``."""
    level = np.clip(distance_mm / max_mm, 0.0, 1.0)
    return np.ascontiguousarray(cv2.applyColorMap((level * 255).astype(np.uint8)[:, None], cv2.COLORMAP_JET)[:, 0, ::-1])


def colour_bar(height: int, max_mm: float, width: int = 64) -> np.ndarray:
    """(height, width, 3) uint8 vertical scale of :func:`distance_colours`, 0 at the bottom,
    ``max_mm`` at the top, ticks labelled in mm."""
    bar = np.full((height, width, 3), 24, dtype=np.uint8)
    top, bottom = 12, height - 12
    levels = np.linspace(max_mm, 0.0, bottom - top)
    bar[top:bottom, 6:22] = distance_colours(levels, max_mm)[:, None, :]
    for fraction in (0.0, 0.5, 1.0):
        y = int(round(bottom - 1 - fraction * (bottom - top - 1)))
        text = f"{fraction * max_mm:g}mm"
        cv2.putText(bar, text, (24, min(height - 3, y + 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return bar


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
    return render_scan(Scan(vertices=vertices, faces=faces), camera, shading=1.0, key_light_deg=0.0).rgb


def grid(
    images: list[np.ndarray],
    columns: int,
    column_labels: list[str] | None = None,
    row_labels: list[str] | None = None,
) -> np.ndarray:
    """Tile equally sized (H, W, 3) images row by row, padding the last row with black;
    ``column_labels`` head the columns on a strip above, ``row_labels`` mark each row's
    first tile."""
    blank = np.zeros_like(images[0])
    tiles = list(images)
    if row_labels is not None:
        for row, text in enumerate(row_labels):
            tiles[row * columns] = label(tiles[row * columns], text)
    rows = [
        side_by_side(*(tiles[i : i + columns] + [blank] * (columns - len(tiles[i : i + columns]))))
        for i in range(0, len(tiles), columns)
    ]
    if column_labels is not None:
        width = images[0].shape[1]
        header = np.full((32, width * columns, 3), 24, dtype=np.uint8)
        for column, text in enumerate(column_labels):
            size = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.55, 1)[0][0]
            origin = (column * width + max(4, (width - size) // 2), 22)
            cv2.putText(header, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
        rows.insert(0, header)
    return np.concatenate(rows, axis=0)


def splat_points(
    points: np.ndarray, camera: Camera, colour: tuple[int, int, int] | np.ndarray = (230, 120, 40)
) -> np.ndarray:
    """(H, W, 3) uint8 image of (N, 3) points seen by ``camera``, one 2x2 dot each, nearer
    points brighter; ``colour`` one RGB for all, or (N, 3) uint8 per point."""
    image = np.full((camera.height, camera.width, 3), 30, dtype=np.uint8)
    pixels, depth = camera.project(points)
    inside = np.isfinite(pixels).all(axis=1)
    colours = np.broadcast_to(np.asarray(colour, dtype=np.float64), (len(points), 3))[inside]
    pixels, depth = np.round(pixels[inside]).astype(int), depth[inside]
    if not len(depth):
        return image
    shade = 1.0 - 0.6 * (depth - depth.min()) / max(float(np.ptp(depth)), 1e-9)
    order = np.argsort(-depth)  # far first, near overwrite
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        x = np.clip(pixels[order, 0] + dx, 0, camera.width - 1)
        y = np.clip(pixels[order, 1] + dy, 0, camera.height - 1)
        image[y, x] = (colours[order] * shade[order, None]).astype(np.uint8)
    return image
