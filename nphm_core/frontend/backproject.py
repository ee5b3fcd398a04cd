"""Lift 2D landmarks to 3D points on the scan by casting rays through their pixels."""
from __future__ import annotations

import dataclasses

import numpy as np

from nphm_core.core.errors import ScanError
from nphm_core.core.render import Camera
from nphm_core.frontend.config import BackprojectParams
from nphm_core.geometry.raycast import MeshRaycaster
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT

MM_PER_UNIT = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


OK, MISSED, SILHOUETTE, GRAZING, NOT_DETECTED = "ok", "missed", "silhouette", "grazing", "not_detected"


@dataclasses.dataclass
class LiftedLandmarks:
    """points: (68, 3) float64 scanner frame, scan units, NaN where dropped;
    status: (68,) one of ok / missed / silhouette / grazing / not_detected."""

    points: np.ndarray
    status: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.status == OK

    def counts(self) -> dict[str, int]:
        return {name: int((self.status == name).sum()) for name in (OK, MISSED, SILHOUETTE, GRAZING, NOT_DETECTED)}


def backproject(
    raycaster: MeshRaycaster,
    camera: Camera,
    depth: np.ndarray,
    pixels: np.ndarray,
    params: BackprojectParams,
    mm_per_unit: float,
) -> LiftedLandmarks:
    """First surface hit of the ray through each landmark pixel.

    A landmark is dropped when its ray misses the scan, when the surface is seen at more
    than ``max_incidence_deg`` from its normal, or when it sits on a silhouette: empty
    pixels within ``edge_window_px`` (the outline of the head or of a hole), or a hit more
    than ``max_depth_jump_mm`` behind the nearest surface in that window (the ray slipped
    past an edge, e.g. off the lip into the mouth). A landmark on the near side of an inner
    edge (eyelid over the eyeball, lip over the open mouth) is kept.

    Args:
        raycaster: the scan's ray-casting scene.
        camera: the render's camera.
        depth: (H, W) the render's depth map, scan units, 0 where empty.
        pixels: (68, 2) landmark pixel positions; NaN rows were not detected.
        params: thresholds.
        mm_per_unit: millimetres per scan unit.
    """
    status = np.full(len(pixels), OK, dtype=object)
    points = np.full((len(pixels), 3), np.nan)
    detected = np.isfinite(pixels).all(axis=1)
    status[~detected] = NOT_DETECTED
    index = np.flatnonzero(detected)
    rays = camera.pixel_rays(pixels[index])
    hits = raycaster.cast(camera.centre[None], rays)

    missed = ~hits.hit
    cosine = np.abs((hits.normal * rays).sum(axis=1)) / np.linalg.norm(rays, axis=1)
    grazing = hits.hit & (cosine < np.cos(np.deg2rad(params.max_incidence_deg)))
    hit_depth = np.where(hits.hit, hits.t, 0.0)
    edge = hits.hit & _near_depth_jump(depth, pixels[index], hit_depth, params.edge_window_px, params.max_depth_jump_mm / mm_per_unit)

    status[index[missed]] = MISSED
    status[index[grazing]] = GRAZING
    status[index[edge & ~grazing]] = SILHOUETTE
    good = index[hits.hit]
    points[good] = camera.centre + rays[hits.hit] * hits.t[hits.hit, None]
    points[status != OK] = np.nan
    return LiftedLandmarks(points, status.astype(str))


def _near_depth_jump(depth: np.ndarray, pixels: np.ndarray, hit_depth: np.ndarray, radius: int, max_jump: float) -> np.ndarray:
    """(N,) True where the window of ``radius`` px holds empty pixels, or a surface more
    than ``max_jump`` in front of the hit."""
    height, width = depth.shape
    centre = np.rint(pixels).astype(int)
    offsets = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(offsets, offsets)
    cols = np.clip(centre[:, 0:1] + du.ravel()[None], 0, width - 1)
    rows = np.clip(centre[:, 1:2] + dv.ravel()[None], 0, height - 1)
    window = depth[rows, cols]
    empty = (window <= 0).any(axis=1)
    nearest = np.where(window > 0, window, np.inf).min(axis=1)
    return empty | (hit_depth - nearest > max_jump)


def check_units(scale_to_canonical: float, declared: str, source: str) -> None:
    """ScanError when a landmark fit's scale says the scan is not in the declared units.

    A scan in metres declared as mm has its landmarks 1000x too close together, so the
    similarity onto the canonical face needs a scale 1000x too large.

    Args:
        scale_to_canonical: s of the fitted raw -> canonical similarity.
        declared: ``data.scan_units``.
        source: the file named in the message.
    """
    implied_mm_per_unit = scale_to_canonical * MM_PER_CANONICAL_UNIT
    guess = min(MM_PER_UNIT, key=lambda unit: abs(np.log(MM_PER_UNIT[unit] / implied_mm_per_unit)))
    ratio = implied_mm_per_unit / MM_PER_UNIT[declared]
    if not 1 / 2.5 < ratio < 2.5:
        raise ScanError(
            f"{source}: the landmarks span {1 / ratio:.3g}x the size of a face in {declared}, so the scan looks like "
            f"it is in {guess}, not {declared} as data.scan_units says"
        )
