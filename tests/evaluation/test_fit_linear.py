"""Fitting a linear head model to partial point clouds, on a synthetic bumpy-sphere model made here.

The "head" is an icosphere of radius 0.3 NPHM units (75 mm). Identity components are
smooth radial bumps of a few mm, expression components smooth bumps displacing along a
fixed direction; one identity component sits on the back of the head, which a frontal
scan (z > 0) never sees.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from nphm_core.evaluation.config import EvaluateFitParams
from nphm_core.evaluation.fit_linear import (
    LANDMARK_COUNT,
    PointObservation,
    fit_linear_model,
    landmark_positions,
)
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT
from nphm_core.models.pca_models import HeadPCA, LinearShapeModel

HEAD_RADIUS = 0.3
"""NPHM units (75 mm)."""

BUMP_WIDTH = 0.08
"""Gaussian sigma of every bump, NPHM units (20 mm)."""

FRONT_IDENTITY_CENTRES = np.array([
    [0.0, 0.0, 1.0], [0.5, 0.3, 0.8], [-0.5, 0.3, 0.8], [0.3, -0.5, 0.8], [-0.4, -0.4, 0.8], [0.0, 0.6, 0.7],
])
BACK_IDENTITY_CENTRE = np.array([0.0, 0.0, -1.0])
EXPRESSION_CENTRES = np.array([[0.0, -0.6, 0.7], [0.6, -0.1, 0.7], [-0.6, -0.1, 0.7]])
EXPRESSION_DIRECTIONS = np.array([[0.0, -0.8, 0.6], [0.6, 0.0, 0.8], [-0.6, 0.5, 0.6]])
BACK_COMPONENT = len(FRONT_IDENTITY_CENTRES)
"""Index of the back-of-head identity component."""

TRUE_IDENTITY = np.array([1.2, -0.8, 0.5, -1.5, 0.9, 0.6, 1.0])
TRUE_EXPRESSION = np.array([1.5, -0.7, 0.8])


@dataclasses.dataclass(frozen=True)
class SyntheticHead:
    model: HeadPCA
    faces: np.ndarray
    landmark_corners: np.ndarray
    landmark_bary: np.ndarray

    def mesh(self, identity: np.ndarray, expression: np.ndarray) -> trimesh.Trimesh:
        vertices = self.model.vertices(identity, expression).astype(np.float64)
        return trimesh.Trimesh(vertices, self.faces, process=False)

    @property
    def all_vertices(self) -> np.ndarray:
        return np.arange(self.model.identity.vertex_count)


def bump_field(vertices: np.ndarray, centre: np.ndarray, amplitude: float) -> np.ndarray:
    """(V,) Gaussian bump around the surface point in direction ``centre``, NPHM units."""
    centre = HEAD_RADIUS * centre / np.linalg.norm(centre)
    return amplitude * np.exp(-np.sum((vertices - centre) ** 2, axis=1) / (2.0 * BUMP_WIDTH**2))


@pytest.fixture(scope="module")
def head() -> SyntheticHead:
    rng = np.random.default_rng(7)
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=HEAD_RADIUS)
    vertices = np.asarray(sphere.vertices)
    radial = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    amplitude = 4.0 / MM_PER_CANONICAL_UNIT
    identity_basis = np.array([
        bump_field(vertices, centre, amplitude)[:, None] * radial
        for centre in np.vstack([FRONT_IDENTITY_CENTRES, BACK_IDENTITY_CENTRE])
    ])
    directions = EXPRESSION_DIRECTIONS / np.linalg.norm(EXPRESSION_DIRECTIONS, axis=1, keepdims=True)
    expression_basis = np.array([
        bump_field(vertices, centre, amplitude)[:, None] * direction
        for centre, direction in zip(EXPRESSION_CENTRES, directions)
    ])
    model = HeadPCA(
        identity=LinearShapeModel(mean=vertices, basis=identity_basis),
        expression=LinearShapeModel(mean=np.zeros_like(vertices), basis=expression_basis),
    )
    faces = np.asarray(sphere.faces)
    front_faces = np.flatnonzero(sphere.triangles_center[:, 2] > 0.5 * HEAD_RADIUS)
    chosen = rng.choice(front_faces, size=LANDMARK_COUNT, replace=False)
    bary = rng.dirichlet(np.ones(3), size=LANDMARK_COUNT)
    return SyntheticHead(model=model, faces=faces, landmark_corners=faces[chosen], landmark_bary=bary)


def frontal_observation(
    head: SyntheticHead,
    rng: np.random.Generator,
    count: int,
    noise_mm: float = 0.0,
    with_normals: bool = True,
    identity: np.ndarray = TRUE_IDENTITY,
    expression: np.ndarray = TRUE_EXPRESSION,
) -> PointObservation:
    """Points sampled on the front half (z > 0) of the true mesh, with face normals and landmarks."""
    mesh = head.mesh(identity, expression)
    points, face_ids = trimesh.sample.sample_surface(mesh, 4 * count, seed=int(rng.integers(1 << 31)))
    front = np.flatnonzero(points[:, 2] > 0.0)[:count]
    points, normals = points[front], np.asarray(mesh.face_normals)[face_ids[front]]
    points = points + rng.normal(scale=noise_mm / MM_PER_CANONICAL_UNIT, size=points.shape)
    if not with_normals:
        normals = np.zeros_like(normals)
    landmarks = landmark_positions(mesh.vertices, head.landmark_corners, head.landmark_bary)
    return PointObservation(points=points, normals=normals, landmarks=landmarks)


def observed_side_error_mm(head: SyntheticHead, vertices: np.ndarray) -> float:
    truth = head.model.vertices(TRUE_IDENTITY, TRUE_EXPRESSION)
    front = truth[:, 2] > 0.0
    return float(np.median(np.linalg.norm(vertices[front] - truth[front], axis=1)) * MM_PER_CANONICAL_UNIT)


def fit(
    head: SyntheticHead,
    observation: PointObservation,
    regularisation: float = 1e-3,
    point_to_plane: bool = True,
    **params,
):
    return fit_linear_model(
        head.model, observation, head.all_vertices, head.landmark_corners, head.landmark_bary,
        EvaluateFitParams(**params), regularisation, point_to_plane,
    )


@pytest.mark.parametrize("noise_mm", [0.0, 0.1])
def test_recovers_identity_and_expression_from_front_half(head, rng, noise_mm):
    observation = frontal_observation(head, rng, count=4000, noise_mm=noise_mm)
    result = fit(head, observation)
    front = np.arange(BACK_COMPONENT)
    assert result.identity.shape == TRUE_IDENTITY.shape and result.expression.shape == TRUE_EXPRESSION.shape
    # Measured over 5 seeds: coefficient errors <= 0.008, vertex error <= 0.0015 mm,
    # residual 0.0006 mm noise-free and 0.067 mm (the median |N(0, 0.1)|) with noise.
    assert np.abs(result.identity[front] - TRUE_IDENTITY[front]).max() < 0.03
    assert np.abs(result.expression - TRUE_EXPRESSION).max() < 0.03
    # The back of the head is never observed: its component stays at the prior's 0.
    assert abs(result.identity[BACK_COMPONENT]) < 1e-3
    assert observed_side_error_mm(head, result.vertices) < 0.02
    assert result.residual_mm < 0.01 + 0.8 * noise_mm
    assert result.vertices.shape == (head.model.identity.vertex_count, 3)


def test_point_to_point_without_normals_converges(head, rng):
    observation = frontal_observation(head, rng, count=4000, with_normals=False)
    result = fit(head, observation)
    front = np.arange(BACK_COMPONENT)
    # Measured over 5 seeds: coefficient errors <= 0.042, vertex error <= 0.015 mm. Points
    # lie inside triangles, so the nearest vertex is ~2 mm off tangentially; that averages out.
    assert np.abs(result.identity[front] - TRUE_IDENTITY[front]).max() < 0.1
    assert np.abs(result.expression - TRUE_EXPRESSION).max() < 0.1
    assert abs(result.identity[BACK_COMPONENT]) < 1e-3
    assert observed_side_error_mm(head, result.vertices) < 0.05
    assert result.residual_mm < 3.0


def test_point_to_plane_off_matches_point_to_point(head, rng):
    observation = frontal_observation(head, rng, count=1000)
    without_normals = dataclasses.replace(observation, normals=np.zeros_like(observation.normals))
    switched_off = fit(head, observation, point_to_plane=False)
    zero_normals = fit(head, without_normals)
    np.testing.assert_allclose(switched_off.identity, zero_normals.identity, atol=1e-9)
    np.testing.assert_allclose(switched_off.expression, zero_normals.expression, atol=1e-9)


def test_landmarks_pull_the_fit_when_points_are_out_of_reach(head, rng):
    observation = frontal_observation(head, rng, count=500)
    # All but 3 points pushed 30 mm outwards, beyond the 10 mm cut-off: landmarks drive the fit.
    points = observation.points.copy()
    points[3:] *= 1.0 + 30.0 / (MM_PER_CANONICAL_UNIT * HEAD_RADIUS)
    observation = dataclasses.replace(observation, points=points)
    result = fit(head, observation)

    def landmark_error_mm(vertices):
        fitted = landmark_positions(vertices, head.landmark_corners, head.landmark_bary)
        return float(np.linalg.norm(fitted - observation.landmarks, axis=1).mean() * MM_PER_CANONICAL_UNIT)

    mean_error = landmark_error_mm(head.model.vertices(np.zeros_like(TRUE_IDENTITY), np.zeros_like(TRUE_EXPRESSION)))
    # Measured: 2.76 mm at the mean, 0.004 mm fitted; 68 exact landmarks pin 9 front components.
    assert landmark_error_mm(result.vertices) < 0.1 * mean_error
    fitted = np.concatenate([result.identity[:BACK_COMPONENT], result.expression])
    truth = np.concatenate([TRUE_IDENTITY[:BACK_COMPONENT], TRUE_EXPRESSION])
    assert fitted @ truth / (np.linalg.norm(fitted) * np.linalg.norm(truth)) > 0.99


def test_regularisation_shrinks_coefficients_with_scarce_data(head, rng):
    observation = frontal_observation(head, rng, count=20)
    observation = dataclasses.replace(observation, landmarks=np.full((LANDMARK_COUNT, 3), np.nan))
    norms = []
    for regularisation in (1e-3, 1.0, 10.0, 1e3):
        result = fit(head, observation, regularisation=regularisation)
        assert np.isfinite(result.identity).all() and np.isfinite(result.expression).all()
        norms.append(np.linalg.norm(np.concatenate([result.identity, result.expression])))
    # Measured norms: 2.8, 1.16, 0.25, 0.003 (the truth's is 3.0).
    assert all(stronger < weaker for weaker, stronger in zip(norms, norms[1:]))
    assert norms[-1] < 0.05 * norms[0]


def test_landmark_positions_are_barycentric_combinations(head):
    vertices = head.model.identity.mean.astype(np.float64)
    positions = landmark_positions(vertices, head.landmark_corners, head.landmark_bary)
    assert positions.shape == (LANDMARK_COUNT, 3)
    expected = sum(head.landmark_bary[:, k, None] * vertices[head.landmark_corners[:, k]] for k in range(3))
    np.testing.assert_allclose(positions, expected)


def test_data_weight_does_not_depend_on_point_count(head, rng):
    observation = frontal_observation(head, rng, count=1000)
    doubled = PointObservation(
        points=np.vstack([observation.points] * 2),
        normals=np.vstack([observation.normals] * 2),
        landmarks=observation.landmarks,
    )
    np.testing.assert_allclose(fit(head, doubled).identity, fit(head, observation).identity, atol=1e-8)


MALFORMED_CASES = (
    "nan points", "points not (N, 3)", "normals shape", "nan normals", "67 landmarks", "half-NaN landmark",
    "vertex id out of range", "float vertex ids", "empty data vertices", "corners shape", "bary not summing to 1",
    "negative regularisation", "nothing within cutoff", "not a HeadPCA",
)


@pytest.mark.parametrize("case", MALFORMED_CASES)
def test_malformed_inputs_raise_one_line_value_errors(head, rng, case):
    observation = frontal_observation(head, rng, count=200)
    model, ids, corners, bary = head.model, head.all_vertices, head.landmark_corners, head.landmark_bary
    params, regularisation = EvaluateFitParams(), 1e-3
    nan_rows = observation.points.copy()
    nan_rows[5, 1] = np.nan
    half_nan_landmarks = observation.landmarks.copy()
    half_nan_landmarks[3, 0] = np.nan
    vertex_count = head.model.identity.vertex_count
    if case == "nan points":
        observation = dataclasses.replace(observation, points=nan_rows)
    elif case == "points not (N, 3)":
        observation = dataclasses.replace(observation, points=observation.points[:, :2])
    elif case == "normals shape":
        observation = dataclasses.replace(observation, normals=observation.normals[1:])
    elif case == "nan normals":
        observation = dataclasses.replace(observation, normals=nan_rows)
    elif case == "67 landmarks":
        observation = dataclasses.replace(observation, landmarks=observation.landmarks[1:])
    elif case == "half-NaN landmark":
        observation = dataclasses.replace(observation, landmarks=half_nan_landmarks)
    elif case == "vertex id out of range":
        ids = np.array([0, vertex_count])
    elif case == "float vertex ids":
        ids = ids.astype(float)
    elif case == "empty data vertices":
        ids = np.array([], dtype=int)
    elif case == "corners shape":
        corners = corners[:10]
    elif case == "bary not summing to 1":
        bary = 2.0 * bary
    elif case == "negative regularisation":
        regularisation = -1.0
    elif case == "nothing within cutoff":
        observation = dataclasses.replace(observation, points=observation.points * 2.0)
    elif case == "not a HeadPCA":
        model = head.model.identity
    with pytest.raises(ValueError) as error:
        fit_linear_model(model, observation, ids, corners, bary, params, regularisation)
    assert "\n" not in str(error.value)


def test_the_fit_settings_reject_zero_rounds_and_a_zero_cutoff():
    for bad in ({"linear_iterations": 0}, {"cutoff_mm": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            EvaluateFitParams(**bad)
