"""Fitting a linear head model (Global or Local PCA) to one partial, sparse point cloud.

This is the paper's protocol for the mesh baselines: a single frontal depth map gives a
point cloud of the front of the head (with normals) and 68 landmarks; identity and
expression coefficients of a :class:`~nphm_core.models.pca_models.HeadPCA` are fitted jointly.

Frame and units: inputs and outputs are in the NPHM canonical frame (FLAME frame x 4,
+y up, +z out of the face), NPHM units (1 unit = 250 mm). Internally every residual is
in millimetres (coordinates times :data:`~nphm_core.scans.morphable.MM_PER_CANONICAL_UNIT`),
so the regularisation weights compare a mean squared residual in mm^2 with squared
coefficients that are ~N(0, 1), whatever the scale of the units.

Each round matches every observed point to its nearest current data vertex (data ->
model, so the unobserved back of the head pulls nothing), drops pairs farther apart
than the cut-off, and solves the regularised linear least squares for all coefficients
at once; the model is linear in them, so a round is one (C, C) solve.
"""
from __future__ import annotations

import dataclasses
import logging

import numpy as np
import scipy.linalg
from scipy.spatial import cKDTree

from nphm_core.evaluation.config import EvaluateFitParams
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT
from nphm_core.models.pca_models import HeadPCA

logger = logging.getLogger(__name__)

LANDMARK_COUNT = 68
"""iBUG-68 landmarks."""

_ROW_BLOCK_VALUES = 1 << 22
"""Float64 values per block of stacked residual rows (32 MiB); bounds memory for
Local PCA models with many components and large point clouds."""

_UNKNOWN_NORMAL_LENGTH = 1e-8
"""Normals shorter than this are 'unknown': those points get point-to-point rows."""

_BARYCENTRIC_SUM_TOLERANCE = 1e-3


@dataclasses.dataclass(frozen=True)
class PointObservation:
    """What a single frontal depth map shows, in the NPHM canonical frame.

    Attributes:
        points: (N, 3) float64 observed surface points, NPHM units.
        normals: (N, 3) unit normals of the observed surface at ``points``; zero rows
            where unknown (those points are fitted point-to-point).
        landmarks: (68, 3) observed iBUG-68 landmark positions, NPHM units; NaN rows
            where not observed.
    """

    points: np.ndarray
    normals: np.ndarray
    landmarks: np.ndarray


@dataclasses.dataclass
class LinearFit:
    """Result of :func:`fit_linear_model`.

    Attributes:
        identity: (C_id,) float64 identity coefficients.
        expression: (C_ex,) float64 expression coefficients.
        vertices: (V, 3) float32 fitted mesh vertices, NPHM canonical frame and units.
        residual_mm: median absolute residual (point-to-plane where the normal is known
            and ``point_to_plane``, else point-to-point) in mm of the observed points
            within the cut-off of the fitted mesh's data vertices, with correspondences
            found on the fitted mesh; if none is within the cut-off, the median distance
            of all observed points to their nearest data vertex.
    """

    identity: np.ndarray
    expression: np.ndarray
    vertices: np.ndarray
    residual_mm: float


def landmark_positions(vertices: np.ndarray, landmark_corners: np.ndarray, landmark_bary: np.ndarray) -> np.ndarray:
    """Landmarks embedded in a mesh as barycentric combinations of triangle corners.

    Args:
        vertices: (V, 3) mesh vertices, any frame and units.
        landmark_corners: (L, 3) int vertex ids of each landmark's triangle.
        landmark_bary: (L, 3) barycentric weights of the landmark in that triangle.

    Returns:
        (L, 3) float64 landmark positions, frame and units of ``vertices``.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {vertices.shape}")
    corners, bary = _check_embedding(landmark_corners, landmark_bary, vertices.shape[0], None)
    return np.einsum("lkd,lk->ld", vertices[corners], bary)


def fit_linear_model(
    model: HeadPCA,
    observation: PointObservation,
    data_vertices: np.ndarray,
    landmark_corners: np.ndarray,
    landmark_bary: np.ndarray,
    params: EvaluateFitParams,
    regularisation: float,
    point_to_plane: bool = True,
) -> LinearFit:
    """Fit identity and expression coefficients of a linear head model to a partial scan.

    Minimises, over ``c = [c_id, c_ex]`` with residuals in mm,

        mean_i r_i(c)^2
        + landmark_weight * mean_l ||lm_l(c) - observed_l||^2
        + regularisation * (||c_id||^2 + ||c_ex||^2),

    where ``i`` runs over the observed points matched (within ``cutoff_mm``) to their
    nearest vertex among ``data_vertices`` on the current mesh, ``r_i`` is the
    point-to-plane distance along the observed normal (or the point-to-point distance
    where the normal is unknown or ``point_to_plane`` is off), and ``l`` runs over the
    observed (non-NaN) landmarks (``landmark_weight``: ``params.linear_landmark_weight``).
    Correspondences are refound up to ``params.linear_iterations``
    times, starting from the mean (zero coefficients); the loop stops early once a
    round finds the same pairs as the one before, as its solve would only repeat.

    Args:
        model: Global or Local PCA, NPHM canonical frame and units.
        observation: points, normals and landmarks in the same frame and units, already
            rigidly aligned to the model.
        data_vertices: (D,) int ids of the model vertices observed points may be matched
            to (e.g. the face region).
        landmark_corners: (68, 3) int vertex ids of the landmark embedding's triangles.
        landmark_bary: (68, 3) barycentric weights of the embedding.
        params: the ``evaluate.fit`` section: ``linear_iterations``, ``linear_landmark_weight``,
            ``cutoff_mm``.
        regularisation: ridge weight on every coefficient, mm^2 per squared coefficient
            (coefficients ~N(0, 1)), >= 0.
        point_to_plane: residuals along the observed normals where they are known; off,
            every point is fitted point-to-point.

    Returns:
        The fitted coefficients, vertices and residual.

    Raises:
        ValueError: malformed inputs (shapes, non-finite points or normals, ids out of
            range, bad parameters), or no observed point within the cut-off of the mean
            mesh; one line.
    """
    if not isinstance(model, HeadPCA):
        raise ValueError(f"model must be a HeadPCA, got {type(model).__name__}")
    vertex_count = model.identity.vertex_count
    _check_regularisation(regularisation)
    points, normals, observed_landmarks = _check_observation(observation)
    data_ids = _check_vertex_ids(data_vertices, vertex_count)
    corners, bary = _check_embedding(landmark_corners, landmark_bary, vertex_count, LANDMARK_COUNT)

    identity_count, expression_count = model.identity.components, model.expression.components
    # All quantities from here on are in mm: residual weights then mean the same thing
    # whatever the units of the model.
    points_mm = points * MM_PER_CANONICAL_UNIT
    mean_mm = (model.identity.mean.astype(np.float64) + model.expression.mean) * MM_PER_CANONICAL_UNIT
    normal_lengths = np.linalg.norm(normals, axis=1)
    along_normal = (normal_lengths > _UNKNOWN_NORMAL_LENGTH) & bool(point_to_plane)
    unit_normals = np.where(along_normal[:, None], normals / np.where(along_normal, normal_lengths, 1.0)[:, None], 0.0)

    landmark_normal, landmark_rhs, landmark_count = _landmark_system(
        model, observed_landmarks, corners, bary, mean_mm, params.linear_landmark_weight
    )
    ridge = np.full(identity_count + expression_count, float(regularisation))

    coefficients = np.zeros(identity_count + expression_count)
    previous_pairs = None
    rounds = 0
    for round_index in range(params.linear_iterations):
        data_mm = _current_vertices(model, coefficients, data_ids) * MM_PER_CANONICAL_UNIT
        matched_points, matched_vertices = _correspondences(data_mm, points_mm, params.cutoff_mm)
        pairs = np.stack([matched_points, matched_vertices])
        if previous_pairs is not None and np.array_equal(pairs, previous_pairs):
            # Same correspondences give the same solve: the remaining rounds change nothing.
            break
        previous_pairs, rounds = pairs, round_index + 1
        if round_index == 0 and matched_points.size == 0:
            raise ValueError(
                f"none of the {points.shape[0]} observed points lies within {params.cutoff_mm} mm "
                f"of the mean mesh's {data_ids.size} data vertices (is the scan aligned to the model?)"
            )
        if matched_points.size == 0:
            logger.warning("round %d: no observed point within %.1f mm; landmarks and prior only",
                           round_index, params.cutoff_mm)
        normal_matrix = landmark_normal + np.diag(ridge)
        rhs = landmark_rhs.copy()
        if matched_points.size:
            data_normal, data_rhs = _data_system(
                model, data_ids[matched_vertices], points_mm[matched_points], mean_mm,
                unit_normals[matched_points], along_normal[matched_points],
            )
            normal_matrix += data_normal / matched_points.size
            rhs += data_rhs / matched_points.size
        coefficients = _solve_symmetric(normal_matrix, rhs)
        logger.debug("round %d: %d of %d points matched", round_index, matched_points.size, points.shape[0])

    data_mm = _current_vertices(model, coefficients, data_ids) * MM_PER_CANONICAL_UNIT
    residual_mm = _median_residual_mm(data_mm, points_mm, unit_normals, along_normal, params.cutoff_mm)
    identity, expression = coefficients[:identity_count], coefficients[identity_count:]
    vertices = model.vertices(identity, expression)
    if not (np.isfinite(coefficients).all() and np.isfinite(vertices).all()):
        raise ValueError("the fit produced non-finite coefficients (degenerate model basis?)")
    logger.info(
        "linear fit: %d points (%d landmarks observed), %d rounds (at most %d), "
        "median residual %.3f mm, |c_id| %.2f, |c_ex| %.2f",
        points.shape[0], landmark_count, rounds, params.linear_iterations, residual_mm,
        np.linalg.norm(identity), np.linalg.norm(expression),
    )
    return LinearFit(identity=identity, expression=expression, vertices=vertices, residual_mm=residual_mm)


def _current_vertices(model: HeadPCA, coefficients: np.ndarray, vertex_ids: np.ndarray) -> np.ndarray:
    """(len(ids), 3) float64 model vertices at ``vertex_ids``, NPHM units."""
    identity_count = model.identity.components
    vertices = model.vertices(coefficients[:identity_count], coefficients[identity_count:])
    return vertices[vertex_ids].astype(np.float64)


def _correspondences(data_mm: np.ndarray, points_mm: np.ndarray, cutoff_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Observed points whose nearest data vertex is within the cut-off (both in mm).

    Returns:
        (M,) ids into the points and (M,) ids of their nearest data vertices.
    """
    distances, nearest = cKDTree(data_mm).query(points_mm, distance_upper_bound=cutoff_mm)
    matched = np.flatnonzero(np.isfinite(distances))
    return matched, nearest[matched]


def _stacked_basis(model: HeadPCA, vertex_ids: np.ndarray) -> np.ndarray:
    """(K, 3, C) float64 basis rows of [identity, expression] at ``vertex_ids``, mm per coefficient."""
    rows = np.concatenate([model.identity.basis[:, vertex_ids], model.expression.basis[:, vertex_ids]], axis=0)
    return np.moveaxis(rows, 0, -1).astype(np.float64) * MM_PER_CANONICAL_UNIT


def _data_system(
    model: HeadPCA,
    vertex_ids: np.ndarray,
    points_mm: np.ndarray,
    mean_mm: np.ndarray,
    unit_normals: np.ndarray,
    along_normal: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Sums ``A^T A`` (C, C) and ``A^T b`` (C,) of the data rows, built in blocks of points.

    With ``B_k`` the (3, C) basis at point k's vertex and ``d_k = point_k - mean_k``, a
    point-to-plane point gives one row ``n_k^T B_k`` with target ``n_k . d_k``, a
    point-to-point point the three rows ``B_k`` with targets ``d_k``; the residuals are
    rows times c minus targets, in mm.
    """
    coefficient_count = model.identity.components + model.expression.components
    normal_matrix = np.zeros((coefficient_count, coefficient_count))
    rhs = np.zeros(coefficient_count)
    block = max(1, _ROW_BLOCK_VALUES // (3 * max(coefficient_count, 1)))
    for start in range(0, vertex_ids.size, block):
        ids, plane = vertex_ids[start:start + block], along_normal[start:start + block]
        basis = _stacked_basis(model, ids)
        offsets = points_mm[start:start + block] - mean_mm[ids]
        normals = unit_normals[start:start + block][plane]
        rows = np.concatenate([
            np.einsum("kd,kdc->kc", normals, basis[plane]),
            basis[~plane].reshape(-1, coefficient_count),
        ])
        targets = np.concatenate([np.einsum("kd,kd->k", normals, offsets[plane]), offsets[~plane].reshape(-1)])
        normal_matrix += rows.T @ rows
        rhs += rows.T @ targets
    return normal_matrix, rhs


def _landmark_system(
    model: HeadPCA,
    observed_landmarks: np.ndarray,
    corners: np.ndarray,
    bary: np.ndarray,
    mean_mm: np.ndarray,
    landmark_weight: float,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Weighted ``A^T A`` (C, C) and ``A^T b`` (C,) of the observed landmarks' rows.

    The weight is ``landmark_weight / L_observed``, so the term is a mean over observed
    landmarks. Landmarks do not depend on correspondences: built once per fit.
    """
    coefficient_count = model.identity.components + model.expression.components
    observed = np.flatnonzero(np.isfinite(observed_landmarks).all(axis=1))
    if observed.size == 0 or landmark_weight == 0.0:
        return np.zeros((coefficient_count, coefficient_count)), np.zeros(coefficient_count), int(observed.size)
    corner_ids, corner_bary = corners[observed], bary[observed]
    corner_basis = _stacked_basis(model, corner_ids.reshape(-1)).reshape(observed.size, 3, 3, coefficient_count)
    rows = np.einsum("lkac,lk->lac", corner_basis, corner_bary).reshape(-1, coefficient_count)
    mean_landmarks = np.einsum("lkd,lk->ld", mean_mm[corner_ids], corner_bary)
    targets = (observed_landmarks[observed] * MM_PER_CANONICAL_UNIT - mean_landmarks).reshape(-1)
    weight = landmark_weight / observed.size
    return weight * (rows.T @ rows), weight * (rows.T @ targets), int(observed.size)


def _solve_symmetric(normal_matrix: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve the (C, C) symmetric positive semi-definite system; min-norm if singular."""
    if rhs.size == 0:
        return rhs.copy()
    try:
        return scipy.linalg.cho_solve(scipy.linalg.cho_factor(normal_matrix), rhs)
    except np.linalg.LinAlgError:
        # Zero regularisation and directions no residual sees (e.g. components confined
        # to the unobserved back of the head): take the minimum-norm solution.
        return scipy.linalg.lstsq(normal_matrix, rhs)[0]


def _median_residual_mm(
    data_mm: np.ndarray, points_mm: np.ndarray, unit_normals: np.ndarray, along_normal: np.ndarray, cutoff_mm: float
) -> float:
    matched_points, matched_vertices = _correspondences(data_mm, points_mm, cutoff_mm)
    if matched_points.size == 0:
        return float(np.median(cKDTree(data_mm).query(points_mm)[0]))
    offsets = data_mm[matched_vertices] - points_mm[matched_points]
    residuals = np.where(
        along_normal[matched_points],
        np.abs(np.einsum("kd,kd->k", unit_normals[matched_points], offsets)),
        np.linalg.norm(offsets, axis=1),
    )
    return float(np.median(residuals))


def _check_regularisation(regularisation: float) -> None:
    if not (np.isfinite(regularisation) and regularisation >= 0.0):
        raise ValueError(f"regularisation must be finite and >= 0, got {regularisation}")


def _check_observation(observation: PointObservation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not isinstance(observation, PointObservation):
        raise ValueError(f"observation must be a PointObservation, got {type(observation).__name__}")
    points = np.asarray(observation.points, dtype=np.float64)
    normals = np.asarray(observation.normals, dtype=np.float64)
    landmarks = np.asarray(observation.landmarks, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    if normals.shape != points.shape:
        raise ValueError(f"normals must be {points.shape} like points, got {normals.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"points must be finite; {int((~np.isfinite(points).all(axis=1)).sum())} rows are not")
    if not np.isfinite(normals).all():
        raise ValueError("normals must be finite (use zero rows for unknown normals)")
    if landmarks.shape != (LANDMARK_COUNT, 3):
        raise ValueError(f"landmarks must be ({LANDMARK_COUNT}, 3), got {landmarks.shape}")
    finite = np.isfinite(landmarks)
    if np.isinf(landmarks).any() or (finite.any(axis=1) & ~finite.all(axis=1)).any():
        raise ValueError("landmark rows must be all finite (observed) or all NaN (not observed)")
    return points, normals, landmarks


def _check_vertex_ids(data_vertices: np.ndarray, vertex_count: int) -> np.ndarray:
    ids = np.asarray(data_vertices)
    if ids.ndim != 1 or ids.size == 0 or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"data_vertices must be a non-empty (D,) integer array, got {ids.shape} {ids.dtype}")
    if ids.min() < 0 or ids.max() >= vertex_count:
        raise ValueError(f"data_vertices must be vertex ids in [0, {vertex_count}), got [{ids.min()}, {ids.max()}]")
    return np.unique(ids)


def _check_embedding(
    landmark_corners: np.ndarray, landmark_bary: np.ndarray, vertex_count: int, landmark_count: int | None
) -> tuple[np.ndarray, np.ndarray]:
    corners = np.asarray(landmark_corners)
    bary = np.asarray(landmark_bary, dtype=np.float64)
    rows = corners.shape[0] if landmark_count is None and corners.ndim == 2 else landmark_count
    if corners.shape != (rows, 3) or not np.issubdtype(corners.dtype, np.integer):
        raise ValueError(f"landmark_corners must be ({rows if rows is not None else 'L'}, 3) integers, "
                         f"got {corners.shape} {corners.dtype}")
    if bary.shape != corners.shape:
        raise ValueError(f"landmark_bary must be {corners.shape} like landmark_corners, got {bary.shape}")
    if corners.size and (corners.min() < 0 or corners.max() >= vertex_count):
        raise ValueError(f"landmark_corners must be vertex ids in [0, {vertex_count})")
    if not np.isfinite(bary).all() or (np.abs(bary.sum(axis=1) - 1.0) > _BARYCENTRIC_SUM_TOLERANCE).any():
        raise ValueError("landmark_bary rows must be finite and sum to 1")
    return corners, bary
