"""Similarity transforms: Umeyama's closed form, inside an outlier-rejecting loop."""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Similarity:
    """x' = scale * rotation @ x + translation (rotation proper: det = +1)."""

    scale: float
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3)."""
        return self.scale * points @ self.rotation.T + self.translation

    def then(self, after: Similarity) -> Similarity:
        """The similarity that applies ``self`` first, then ``after``."""
        return Similarity(
            after.scale * self.scale,
            after.rotation @ self.rotation,
            after.scale * after.rotation @ self.translation + after.translation,
        )

    def to_json(self) -> dict:
        return {"s": float(self.scale), "R": self.rotation.tolist(), "t": self.translation.tolist()}

    @classmethod
    def from_json(cls, data: dict) -> Similarity:
        return cls(float(data["s"]), np.array(data["R"]), np.array(data["t"]))


def umeyama(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> Similarity:
    """Least-squares similarity mapping ``source`` onto ``target`` (Umeyama 1991).

    A reflection never comes out: when the best orthogonal map is one, the closest proper
    rotation is returned instead (the sign correction of Umeyama's S matrix).

    Args:
        source, target: (N, 3) corresponding points, N >= 3 not collinear.
        weights: (N,) non-negative, or None for equal weights.
    """
    weights = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=np.float64)
    weights = weights / weights.sum()
    mean_source, mean_target = weights @ source, weights @ target
    centred_source, centred_target = source - mean_source, target - mean_target
    covariance = (centred_target * weights[:, None]).T @ centred_source
    u, singular, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    variance = weights @ (centred_source**2).sum(axis=1)
    scale = float(np.trace(np.diag(singular) @ sign) / variance)
    return Similarity(scale, rotation, mean_target - scale * rotation @ mean_source)


@dataclasses.dataclass(frozen=True)
class RobustFit:
    transform: Similarity
    inliers: np.ndarray  # (N,) bool
    residuals: np.ndarray  # (N,) distances in the target frame


def robust_umeyama(
    source: np.ndarray,
    target: np.ndarray,
    inlier_distance: float,
    iterations: int,
    min_inliers: int,
    weights: np.ndarray | None = None,
) -> RobustFit:
    """Umeyama inside a loop that drops points whose residual exceeds ``inlier_distance``.

    Each round refits on the current inliers; the loop stops when the inlier set no longer
    changes. The worst points go first: at most a quarter of the inliers are dropped per
    round, so a few gross outliers cannot drag the first fit into rejecting good points.

    Args:
        source, target: (N, 3) correspondences.
        inlier_distance: residual threshold, target-frame units.
        iterations: maximum rounds.
        min_inliers: ValueError when fewer points than this survive.
        weights: (N,) per-point weights of every fit (None: equal).
    """
    weights = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=np.float64)
    inliers = np.ones(len(source), dtype=bool)
    transform = umeyama(source, target, weights)
    for _ in range(iterations):
        residuals = np.linalg.norm(transform.apply(source) - target, axis=1)
        candidates = residuals <= inlier_distance
        worst_allowed = max(1, inliers.sum() // 4)
        dropped = np.flatnonzero(inliers & ~candidates)
        if dropped.size > worst_allowed:
            dropped = dropped[np.argsort(residuals[dropped])[::-1][:worst_allowed]]
        updated = inliers.copy()
        updated[dropped] = False
        updated |= candidates & ~inliers  # points that came back within the threshold
        if updated.sum() < min_inliers:
            raise ValueError(f"only {updated.sum()} of {len(source)} landmarks fit within {inlier_distance:g}")
        if np.array_equal(updated, inliers):
            break
        inliers = updated
        transform = umeyama(source[inliers], target[inliers], weights[inliers])
    residuals = np.linalg.norm(transform.apply(source) - target, axis=1)
    return RobustFit(transform, inliers, residuals)
