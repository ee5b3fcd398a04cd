"""Lift 2D landmarks to 3D points on the scan by casting rays through their pixels."""
from __future__ import annotations

import dataclasses

import numpy as np

from nphm_core.frontend.config import BackprojectParams
from nphm_core.geometry.raycast import MeshRaycaster
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT, MM_PER_UNIT
from nphm_core.pipeline.errors import ScanError
from nphm_core.scans.morphable import LANDMARKS_USED
from nphm_core.scans.render import Camera

UNIT_TOLERANCE = 2.5
"""A scan's size may differ from the template face's by this factor either way (heads
vary by well under 1.5x); the units are 10x apart, so at most one is within it."""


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
    mm_per_unit: float | None,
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
        mm_per_unit: millimetres per scan unit; None when the units are not known yet
            (``auto``): no depth-jump test, only the empty-pixel one.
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
    max_jump = np.inf if mm_per_unit is None else params.max_depth_jump_mm / mm_per_unit
    edge = hits.hit & _near_depth_jump(depth, pixels[index], hit_depth, params.edge_window_px, max_jump)

    status[index[missed]] = MISSED
    status[index[grazing]] = GRAZING
    status[index[edge & ~grazing]] = SILHOUETTE
    good = index[hits.hit]
    points[good] = camera.centre + rays[hits.hit] * hits.t[hits.hit, None]
    points[status != OK] = np.nan
    return LiftedLandmarks(points, status.astype(str))


def lift_landmarks(
    raycaster: MeshRaycaster,
    camera: Camera,
    depth: np.ndarray,
    pixels: np.ndarray,
    params: BackprojectParams,
    units: str,
    canonical: np.ndarray,
    source: str,
) -> tuple[LiftedLandmarks, str, float | None]:
    """:func:`backproject` in declared units, or with ``auto`` in the units estimated from
    the landmarks' spread against ``canonical`` (68, 3) (the template's, NPHM units).

    Returns:
        The lifted landmarks, the units used and the estimated mm per unit (None unless ``auto``).
    """
    estimate = None
    if units == "auto":
        units, estimate = estimate_units(backproject(raycaster, camera, depth, pixels, params, None).points, canonical, source)
    return backproject(raycaster, camera, depth, pixels, params, MM_PER_UNIT[units]), units, estimate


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


def landmark_spread(points: np.ndarray) -> float:
    """RMS distance of (N, 3) points to their centroid (any units)."""
    return float(np.sqrt(((points - points.mean(axis=0)) ** 2).sum(axis=1).mean()))


def estimate_units(lifted: np.ndarray, canonical: np.ndarray, source: str) -> tuple[str, float]:
    """The scan's units from the size of its landmarks against the template face's.

    Args:
        lifted: (68, 3) back-projected landmarks, scanner frame and units, NaN where dropped.
        canonical: (68, 3) the template's landmarks, canonical frame (NPHM units).
        source: the file named in an error.

    Returns:
        The unit of :data:`MM_PER_UNIT` nearest the estimate, and the estimate (mm per unit).

    Raises:
        ScanError: too few landmarks to measure, or no unit within :data:`UNIT_TOLERANCE`.
    """
    used = LANDMARKS_USED[np.isfinite(lifted[LANDMARKS_USED]).all(axis=1)]
    if len(used) < 8:
        raise ScanError(f"{source}: only {len(used)} landmarks on the scan, too few to estimate its units (data.scan_units: auto)")
    estimate = landmark_spread(canonical[used]) * MM_PER_CANONICAL_UNIT / landmark_spread(lifted[used])
    unit = min(MM_PER_UNIT, key=lambda name: abs(np.log(MM_PER_UNIT[name] / estimate)))
    if abs(np.log(MM_PER_UNIT[unit] / estimate)) > np.log(UNIT_TOLERANCE):
        raise ScanError(
            f"{source}: the face measures {estimate:.3g} mm per scan unit, which is none of "
            f"{', '.join(MM_PER_UNIT)}; set data.scan_units"
        )
    return unit, float(estimate)


def check_units(scale_to_canonical: float, declared: str, source: str, setting: str = "data.scan_units") -> None:
    """ScanError when a landmark fit's scale says the scan is not in the declared units.

    A scan in metres declared as mm has its landmarks 1000x too close together, so the
    similarity onto the canonical face needs a scale 1000x too large.

    Args:
        scale_to_canonical: s of the fitted raw -> canonical similarity.
        declared: the declared unit.
        source: the file named in the message.
        setting: where the unit was declared, for the message.
    """
    implied_mm_per_unit = scale_to_canonical * MM_PER_CANONICAL_UNIT
    guess = min(MM_PER_UNIT, key=lambda unit: abs(np.log(MM_PER_UNIT[unit] / implied_mm_per_unit)))
    ratio = implied_mm_per_unit / MM_PER_UNIT[declared]
    if not 1 / UNIT_TOLERANCE < ratio < UNIT_TOLERANCE:
        raise ScanError(
            f"{source}: the landmarks span {1 / ratio:.3g}x the size of a face in {declared}, so the scan looks like "
            f"it is in {guess}, not {declared} as {setting} says"
        )
