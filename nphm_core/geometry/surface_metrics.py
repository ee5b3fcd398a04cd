"""Surface reconstruction metrics of the NPHM paper (sec. 5): L1-Chamfer, normal consistency, F-score.

All metrics compare two point sets sampled on a predicted and a ground-truth surface. Inputs
are in the NPHM canonical frame (1 unit = 250 mm); distances come out in millimetres.

- L1-Chamfer: mean of the two directed mean nearest-neighbour distances, in mm.
- Normal consistency: mean of the two directed means of |cos| between a point's normal and
  the normal of its nearest neighbour on the other surface (sign-agnostic, so inconsistently
  oriented normals are not penalised).
- F-score at threshold t: 2PR / (P + R) with precision P = share of predicted points within t
  of the truth and recall R = share of true points within t of the prediction.

The paper samples ~250k points on each surface and restricts them to a region (head below
the torso cut, or the face) before comparing; :func:`restrict` does the latter.
"""
from __future__ import annotations

import dataclasses
import logging

import numpy as np
from scipy.spatial import cKDTree

from nphm_core.geometry.regions import region_masks
from nphm_core.geometry.sampling import sample_barycentric
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT

logger = logging.getLogger(__name__)

DEFAULT_THRESHOLDS_MM = (1.0, 1.5, 5.0)
"""F-score thresholds reported by :func:`compare_surfaces` (the paper's headline one is 1.5 mm)."""


def _check_points(points: np.ndarray, name: str) -> np.ndarray:
    """``points`` as an (N, 3) float64 array; ValueError if empty, misshapen or non-finite."""
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {array.shape}")
    if array.shape[0] == 0:
        raise ValueError(f"{name} is empty")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} has non-finite values")
    return array


@dataclasses.dataclass(frozen=True)
class SurfaceSamples:
    """Points sampled on a surface, with the surface normal at each point.

    Attributes:
        points: (N, 3) float64 positions in the NPHM canonical frame, NPHM units.
        normals: (N, 3) float64 unit normals (orientation does not matter to the metrics).

    N may be 0 (e.g. after :func:`restrict` to an absent region); the metrics reject that.
    """

    points: np.ndarray
    normals: np.ndarray

    def __post_init__(self) -> None:
        points = np.asarray(self.points, dtype=np.float64)
        normals = np.asarray(self.normals, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape:
            raise ValueError(f"points and normals must both be (N, 3), got {points.shape} and {normals.shape}")
        if not (np.isfinite(points).all() and np.isfinite(normals).all()):
            raise ValueError("surface samples have non-finite points or normals")
        # Frozen dataclass: store the float64 arrays through object.__setattr__.
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "normals", normals)

    def __len__(self) -> int:
        return self.points.shape[0]


def sample_surface(
    vertices: np.ndarray,
    faces: np.ndarray,
    count: int,
    rng: np.random.Generator,
    face_mask: np.ndarray | None = None,
) -> SurfaceSamples:
    """Sample points uniformly by area on a triangle mesh.

    Args:
        vertices: (V, 3) float vertex positions, NPHM canonical frame and units.
        faces: (F, 3) int vertex indices; the winding gives the normal direction.
        count: number of points to draw (>= 1).
        rng: source of randomness.
        face_mask: optional (F,) bool; only faces where it is True are sampled.

    Returns:
        :class:`SurfaceSamples` with ``count`` points and the (unit) normal of the face
        each point lies on.

    Raises:
        ValueError: bad shapes, indices or values, or no sampleable area.
    """
    vertices = _check_points(vertices, "vertices")
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be an (F, 3) integer array, got {faces.dtype} {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= vertices.shape[0]):
        raise ValueError(f"faces index vertices outside [0, {vertices.shape[0]})")
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")

    if face_mask is not None:
        face_mask = np.asarray(face_mask)
        if face_mask.dtype != bool or face_mask.shape != (faces.shape[0],):
            raise ValueError(f"face_mask must be a ({faces.shape[0]},) bool array, got {face_mask.dtype} {face_mask.shape}")
    face_ids, bary = sample_barycentric(vertices, faces, count, rng, face_mask)
    corners = vertices[faces[face_ids]]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    points = np.einsum("nk,nkc->nc", bary, corners)
    normals = cross / np.linalg.norm(cross, axis=1, keepdims=True)
    return SurfaceSamples(points=points, normals=normals)


def restrict(samples: SurfaceSamples, mask: np.ndarray) -> SurfaceSamples:
    """Keep the samples where ``mask`` (an (N,) bool array) is True, e.g. a face region."""
    mask = np.asarray(mask)
    if mask.dtype != bool or mask.shape != (len(samples),):
        raise ValueError(f"mask must be a ({len(samples)},) bool array, got {mask.dtype} {mask.shape}")
    return SurfaceSamples(points=samples.points[mask], normals=samples.normals[mask])


def _nearest(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each source point: (distance in mm, index) of its nearest target point."""
    distances, indices = cKDTree(target).query(source, k=1, workers=-1)
    return distances * MM_PER_CANONICAL_UNIT, indices


def _chamfer_from(pred_to_truth_mm: np.ndarray, truth_to_pred_mm: np.ndarray) -> float:
    return float(0.5 * (pred_to_truth_mm.mean() + truth_to_pred_mm.mean()))


def _fscore_from(pred_to_truth_mm: np.ndarray, truth_to_pred_mm: np.ndarray, threshold_mm: float) -> float:
    if not (np.isfinite(threshold_mm) and threshold_mm > 0):
        raise ValueError(f"threshold_mm must be positive and finite, got {threshold_mm}")
    precision = float(np.mean(pred_to_truth_mm <= threshold_mm))
    recall = float(np.mean(truth_to_pred_mm <= threshold_mm))
    if precision + recall == 0.0:
        return 0.0
    return 2.0 * precision * recall / (precision + recall)


def _normal_consistency_from(
    pred: SurfaceSamples, truth: SurfaceSamples, pred_to_truth: np.ndarray, truth_to_pred: np.ndarray
) -> float:
    # |cos| with unit normals; clipped because rounding can put |n.n| a hair above 1.
    pred_cos = np.abs(np.einsum("ij,ij->i", pred.normals, truth.normals[pred_to_truth]))
    truth_cos = np.abs(np.einsum("ij,ij->i", truth.normals, pred.normals[truth_to_pred]))
    return float(0.5 * (np.clip(pred_cos, 0.0, 1.0).mean() + np.clip(truth_cos, 0.0, 1.0).mean()))


def chamfer_l1_mm(pred: np.ndarray, truth: np.ndarray) -> float:
    """L1-Chamfer distance in mm between (N, 3) and (M, 3) point sets in NPHM units.

    Mean of the mean nearest-neighbour distance pred -> truth and truth -> pred.
    """
    pred, truth = _check_points(pred, "pred"), _check_points(truth, "truth")
    return _chamfer_from(_nearest(pred, truth)[0], _nearest(truth, pred)[0])


def fscore(pred: np.ndarray, truth: np.ndarray, threshold_mm: float) -> float:
    """F-score in [0, 1] of (N, 3) vs (M, 3) point sets in NPHM units at ``threshold_mm`` (inclusive)."""
    pred, truth = _check_points(pred, "pred"), _check_points(truth, "truth")
    return _fscore_from(_nearest(pred, truth)[0], _nearest(truth, pred)[0], threshold_mm)


def normal_consistency(pred: SurfaceSamples, truth: SurfaceSamples) -> float:
    """Normal consistency in [0, 1]: mean over both directions of |cos| to the nearest neighbour's normal."""
    _check_points(pred.points, "pred points")
    _check_points(truth.points, "truth points")
    pred_to_truth = _nearest(pred.points, truth.points)[1]
    truth_to_pred = _nearest(truth.points, pred.points)[1]
    return _normal_consistency_from(pred, truth, pred_to_truth, truth_to_pred)


def compare_surfaces(
    pred: SurfaceSamples, truth: SurfaceSamples, thresholds_mm: tuple[float, ...] = DEFAULT_THRESHOLDS_MM
) -> dict[str, float]:
    """All metrics at once, sharing one nearest-neighbour query per direction.

    Args:
        pred: samples on the reconstructed surface (NPHM frame and units).
        truth: samples on the ground-truth surface (same frame).
        thresholds_mm: F-score thresholds in mm.

    Returns:
        ``{"chamfer_l1_mm", "normal_consistency", "fscore_<t>mm" for each t}``, with ``<t>``
        formatted by ``{t:g}`` (``fscore_1mm``, ``fscore_1.5mm``, ``fscore_5mm`` by default).
    """
    _check_points(pred.points, "pred points")
    _check_points(truth.points, "truth points")
    pred_to_truth_mm, pred_to_truth = _nearest(pred.points, truth.points)
    truth_to_pred_mm, truth_to_pred = _nearest(truth.points, pred.points)
    metrics = {
        "chamfer_l1_mm": _chamfer_from(pred_to_truth_mm, truth_to_pred_mm),
        "normal_consistency": _normal_consistency_from(pred, truth, pred_to_truth, truth_to_pred),
    }
    for threshold in thresholds_mm:
        metrics[f"fscore_{threshold:g}mm"] = _fscore_from(pred_to_truth_mm, truth_to_pred_mm, threshold)
    logger.debug("compared %d predicted with %d true points: %s", len(pred), len(truth), metrics)
    return metrics


def surface_comparison(
    vertices: np.ndarray,
    faces: np.ndarray,
    scan_samples: SurfaceSamples,
    registration: np.ndarray,
    face_mask: np.ndarray,
    count: int,
    rng: np.random.Generator,
    sampled_faces: np.ndarray | None = None,
) -> dict[str, dict[str, float]]:
    """{"head": metrics, "face": metrics} of a mesh against a scan's samples, both cut to
    the same regions of the subject's registration.

    Args:
        vertices, faces: (V, 3) float and (F, 3) int mesh, canonical frame, NPHM units.
        scan_samples: the scan's surface samples.
        registration: (R, 3) the subject's registration vertices, same frame.
        face_mask: (R,) bool, the registration's face region.
        count: samples drawn on the mesh.
        rng: draws them.
        sampled_faces: (F,) bool, the triangles of the mesh to sample (None: all).

    Raises:
        ValueError: the mesh has no faces.
    """
    if len(faces) == 0:
        raise ValueError("reconstruction is empty (no zero level set in the bounding box)")
    predicted = sample_surface(vertices, faces, count, rng, face_mask=sampled_faces)
    masks_pred = region_masks(predicted.points, registration, face_mask)
    masks_truth = region_masks(scan_samples.points, registration, face_mask)
    return {
        region: compare_surfaces(restrict(predicted, masks_pred[region]), restrict(scan_samples, masks_truth[region]))
        for region in ("head", "face")
    }
