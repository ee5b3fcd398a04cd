"""The similarity from a scan's landmarks to the template's (the ``rigid_align`` fit).

One function serves the stage and the model's API, so a scan aligned by either lands in
the same canonical frame.
"""
from __future__ import annotations

import numpy as np

from nphm_core.frontend.config import LandmarkGroupWeights, RigidAlignParams
from nphm_core.geometry.similarity import RobustFit, robust_umeyama
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT
from nphm_core.pipeline.errors import ScanError
from nphm_core.scans.morphable import LANDMARKS_USED


def landmark_weights(groups: LandmarkGroupWeights) -> np.ndarray:
    """(68,) per-landmark weights from per-group ones (jaw contour 0)."""
    weights = np.zeros(68)
    weights[17:27], weights[27:36], weights[36:48], weights[48:68] = groups.brows, groups.nose, groups.eyes, groups.mouth
    return weights


def align_landmarks(
    points: np.ndarray, target: np.ndarray, params: RigidAlignParams, source: str
) -> tuple[RobustFit, np.ndarray]:
    """Robust weighted Umeyama similarity of a scan's landmarks onto the template's.

    Args:
        points: (68, 3) float iBUG landmarks, scanner frame and units, NaN rows not seen.
        target: (68, 3) the template's mean-face landmarks, canonical frame, NPHM units.
        params: the ``rigid_align`` section (inlier radius, iterations, weights).
        source: what the landmarks belong to, for messages.

    Returns:
        The fit (transform raw -> canonical, inliers and residuals over ``used``) and
        ``used``, the ids of ``LANDMARKS_USED`` that were seen.

    Raises:
        ScanError: too few landmarks or a degenerate fit (the caller checks the scale
            against the scan's units with :func:`check_units`).
    """
    used = LANDMARKS_USED[np.isfinite(points[LANDMARKS_USED]).all(axis=1)]
    if len(used) < params.min_inliers:
        raise ScanError(f"{source}: only {len(used)} usable landmarks (need {params.min_inliers})")
    try:
        fit = robust_umeyama(
            points[used], target[used], params.inlier_mm / MM_PER_CANONICAL_UNIT, params.iterations,
            params.min_inliers, landmark_weights(params.weights)[used],
        )  # fmt: skip
    except ValueError as error:
        raise ScanError(f"{source}: {error}") from None
    return fit, used
