"""The joint FLAME fit recovers known coefficients from noise-free scans of the model itself."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nphm_core.geometry.normals import vertex_normals
from nphm_core.geometry.units import NPHM_UNITS_PER_METRE
from nphm_core.registration.config import FlameFitParams
from nphm_core.registration.flame_fit import ScanTarget, fit_subject, frame_correction
from nphm_core.scans.morphable import JOINT_NAMES, Region


@pytest.fixture(scope="module")
def model(synthetic_head):
    return synthetic_head


def _scans(model, shape, expressions, jaws):
    targets = []
    for expression, jaw in zip(expressions, jaws):
        pose = np.zeros(15)
        pose[3 * JOINT_NAMES.index("jaw")] = jaw
        vertices = NPHM_UNITS_PER_METRE * model.vertices(shape, expression, pose)
        targets.append(ScanTarget(vertices, vertex_normals(vertices, model.faces), model.landmarks(vertices)))
    return targets


def test_fit_recovers_known_coefficients_on_noise_free_scans(model):
    rng = np.random.default_rng(4)
    num_shape = 10
    shape = np.zeros(model.num_shape)
    shape[:num_shape] = rng.normal(size=num_shape)
    expressions = np.zeros((2, model.num_expression))
    expressions[0, model.expression_index("mouthSmile_L")] = expressions[0, model.expression_index("mouthSmile_R")] = 0.7
    expressions[1, model.expression_index("browInnerUp")] = 0.8
    jaws = [0.12, 0.0]
    params = FlameFitParams(shape_components=num_shape, iterations=400, shape_regularisation=1e-6, expression_regularisation=1e-6, jaw_regularisation=1e-6)
    face = np.flatnonzero(model.vertex_regions == Region.FACE)
    # The whole head enters the data term: with the face alone, components that shape only
    # the back of the head are not observable.
    fit = fit_subject(model, _scans(model, shape, expressions, jaws), np.arange(model.num_vertices), params)

    truth = np.stack([NPHM_UNITS_PER_METRE * model.vertices(shape, e, np.r_[np.zeros(6), j, 0, 0, np.zeros(6)]) for e, j in zip(expressions, jaws)])
    vertex_error_mm = np.linalg.norm(fit.vertices[:, face] - truth[:, face], axis=-1) * 250.0
    assert np.median(vertex_error_mm) < 0.2
    # The shared scale and the first identity component (overall size) trade against each
    # other; every other identity component is determined.
    assert fit.scale == pytest.approx(1.0, abs=0.03)
    np.testing.assert_allclose(fit.shape[1:], shape[1:num_shape], atol=0.15)
    np.testing.assert_allclose(fit.jaw[:, 0], jaws, atol=0.02)
    assert fit.expression[1, model.expression_index("browInnerUp")] == pytest.approx(0.8, abs=0.1)
    # Smile blendshapes overlap others (cheek squint, dimples): the weight comes back within 0.2.
    assert fit.expression[0, model.expression_index("mouthSmile_L")] == pytest.approx(0.7, abs=0.2)


def test_a_fit_far_from_its_landmarks_is_reported_as_failed(model):
    from nphm_core.pipeline.errors import ScanError

    targets = _scans(model, np.zeros(model.num_shape), np.zeros((1, model.num_expression)), [0.0])
    targets[0].landmarks = targets[0].landmarks + np.random.default_rng(0).normal(scale=0.2, size=(68, 3))  # 50 mm noise
    params = FlameFitParams(shape_components=5, rigid_iterations=5, iterations=5)
    with pytest.raises(ScanError, match="fit diverged"):
        fit_subject(model, targets, np.flatnonzero(model.vertex_regions == Region.FACE), params)


def test_the_frame_correction_undoes_a_known_turn_of_the_scan(model):
    """A scan of the model turned by 4 deg and shifted 3 mm (as a biased landmark frame
    leaves it): the fit's frame correction maps it back onto the unturned model, and the
    corrected fitted mesh is the unturned model's surface."""
    rng = np.random.default_rng(7)
    shape = np.zeros(model.num_shape)
    shape[:5] = rng.normal(size=5)
    (target,) = _scans(model, shape, np.zeros((1, model.num_expression)), [0.0])
    unturned = target.points.copy()
    turn = Rotation.from_euler("xy", [4.0, -2.0], degrees=True).as_matrix()
    shift = np.array([3.0, -1.0, 2.0]) / 250.0  # mm -> NPHM units
    centre = unturned.mean(axis=0)
    turned = (unturned - centre) @ turn.T + centre + shift
    scan = ScanTarget(turned, vertex_normals(turned, model.faces), model.landmarks(turned))
    params = FlameFitParams(shape_components=5, iterations=300, shape_regularisation=1e-6, expression_regularisation=1e-6, jaw_regularisation=1e-6)
    fit = fit_subject(model, [scan], np.arange(model.num_vertices), params)
    correction = frame_correction(fit, 0)
    back_mm = np.linalg.norm(correction.apply(turned) - unturned, axis=1) * 250.0
    assert np.median(back_mm) < 0.3, np.median(back_mm)
    angle = np.degrees(Rotation.from_matrix(correction.rotation @ turn).magnitude())
    assert angle < 0.2, angle
    fitted_mm = np.linalg.norm(correction.apply(fit.vertices[0]) - unturned, axis=1) * 250.0
    assert np.median(fitted_mm) < 0.3, np.median(fitted_mm)
