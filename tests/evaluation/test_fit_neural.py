"""Fitting the neural head model to sparse points: identity, expression, regularisers, divergence.

The identity network is the toy one of ``toy_training`` (sphere subjects of radii RADII),
trained briefly so that the codes tell the radii apart. Observations are points on the
front (face) side only, as from a frontal depth map.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from toy_training import RADII, SMALL_NETWORK, identity_trainer, sphere_project

from nphm_core.evaluation.config import EvaluateFitParams
from nphm_core.evaluation.fit_neural import _PoseCorrection, fit_expression, fit_identity
from nphm_core.models.anchors import choose_anchors
from nphm_core.models.config import ExpressionModelParams
from nphm_core.models.expression_network import ExpressionNetwork, invert_deformation
from nphm_core.models.identity_network import IdentityNetwork, sdf_with_gradient

IDENTITY_TRAINING_STEPS = 150
OBSERVED_POINTS = 300
EXPRESSION_SUBJECT = 1
EXPRESSION_CONFIG = ExpressionModelParams(expression_dim=4, identity_dim=3, hidden=32, layers=3, skip_layer=2)
FACE_TRANSLATION = torch.tensor([0.0, -0.5, 0.3])
"""Offset of the face region per unit of expression code component 0, NPHM units."""
FACE_SCALING_CENTRE = torch.tensor([0.0, 0.0, 0.3])
TRUE_EXPRESSION = torch.tensor([0.12, 0.15, 0.0, 0.0])


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny networks on shared cores: intra-op threads cost far more than they gain (measured
    ~14x slower per step with 2 threads on a loaded 2-core machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def toy_identity(one_thread, tmp_path_factory):
    """(network, (S, D) trained codes, detached); the network's .grad cleared."""
    root = tmp_path_factory.mktemp("fit_spheres")
    layout, subjects = sphere_project(root)
    trainer, objective, _ = identity_trainer(layout, subjects, root / "work", steps=IDENTITY_TRAINING_STEPS)
    trainer.run(objective)
    network = trainer.network
    for parameter in network.parameters():
        parameter.grad = None  # left by training; the fits must add none
    return network, trainer.codes.weight.detach().clone()



def fit_params(**overrides) -> EvaluateFitParams:
    """The paper's fit settings (1000 steps, 10 Newton iterations), with overrides."""
    return EvaluateFitParams(**{"identity_steps": 1000, "expression_steps": 1000, "root_iterations": 10, **overrides})


def front_directions(count: int, seed: int) -> torch.Tensor:
    """(count, 3) unit vectors with z > 0.2: the face side the toy registrations mark as face."""
    directions = torch.randn(8 * count, 3, generator=torch.Generator().manual_seed(seed))
    directions = directions / directions.norm(dim=1, keepdim=True)
    return directions[directions[:, 2] > 0.2][:count]


def level_set_points(network, code: torch.Tensor, points: torch.Tensor, newton_steps: int = 3) -> torch.Tensor:
    """(N, 3) points moved onto the zero level set of SDF(., code) by Newton steps along the gradient."""
    points = points[None]
    for _ in range(newton_steps):
        sdf, gradient = sdf_with_gradient(network, points, code[None], create_graph=False)
        points = (points - (sdf / gradient.square().sum(dim=-1))[..., None] * gradient).detach()
    return points[0]


def mean_abs_sdf(network, points: torch.Tensor, code: torch.Tensor) -> float:
    with torch.no_grad():
        return float(network(points[None], code[None]).abs().mean())


@pytest.mark.parametrize("subject", [0, 3])
def test_identity_fit_recovers_a_training_subject_from_its_front_half(toy_identity, subject):
    """Smallest and largest sphere, fitted from the mean code on 300 front points.

    Measured (subject 0 / 3): mean |SDF| at the points 0.057 / 0.060 (mean code) ->
    2.6e-4 / 1.5e-4 (fit); |SDF_fit - SDF_k| within 0.03 units of the surface 3.0e-4 /
    1.7e-4 vs 0.057 / 0.060 for the mean code; on the whole sphere, unseen back
    included, fit 0.0098 / 0.0131 vs 0.037 / 0.041 for the best other training code;
    ||z_fit - z_k|| 0.105 / 0.086 vs 0.155 / 0.153 from the mean code. (The nearest
    training code by distance is z_k too, but only by 7% / 4%: a front half does not
    determine the code components the back and the unseen anchors depend on.)
    """
    network, codes = toy_identity
    mean_code = codes.mean(dim=0)
    target_code = codes[subject]
    points = level_set_points(network, target_code, front_directions(OBSERVED_POINTS, seed=0) * RADII[subject])
    assert mean_abs_sdf(network, points, target_code) < 1e-5

    fit = fit_identity(network, points, mean_code, fit_params(identity_steps=200))

    assert fit.code.shape == (network.code_dim,) and not fit.code.requires_grad
    assert len(fit.losses) == 200 and fit.seconds > 0
    assert all(parameter.grad is None for parameter in network.parameters())
    mean_error = mean_abs_sdf(network, points, mean_code)
    fit_error = mean_abs_sdf(network, points, fit.code)
    assert fit.losses[0] == pytest.approx(mean_error, rel=1e-5)
    assert fit_error < 2e-3 and fit_error < mean_error / 20, (fit_error, mean_error)

    # The fitted SDF agrees with subject k's near the points, not only on them.
    _, gradient = sdf_with_gradient(network, points[None], target_code[None], create_graph=False)
    normals = gradient[0] / gradient[0].norm(dim=1, keepdim=True)
    band = torch.cat([points + offset * normals for offset in (-0.03, -0.015, 0.015, 0.03)])
    with torch.no_grad():
        target_sdf = network(band[None], target_code[None])
        fit_deviation = float((network(band[None], fit.code[None]) - target_sdf).abs().mean())
        mean_deviation = float((network(band[None], mean_code[None]) - target_sdf).abs().mean())
    assert fit_deviation < 3e-3 and fit_deviation < mean_deviation / 10, (fit_deviation, mean_deviation)

    # The whole sphere, unseen back half included: the fit is subject k's shape.
    directions = torch.randn(1000, 3, generator=torch.Generator().manual_seed(1))
    sphere = directions / directions.norm(dim=1, keepdim=True) * RADII[subject]
    other_errors = [mean_abs_sdf(network, sphere, code) for index, code in enumerate(codes) if index != subject]
    fit_sphere_error = mean_abs_sdf(network, sphere, fit.code)
    assert fit_sphere_error < 0.5 * min(other_errors), (fit_sphere_error, other_errors)
    assert (fit.code - target_code).norm() < 0.85 * (mean_code - target_code).norm()


@pytest.fixture(scope="module")
def face_expression(toy_identity):
    """An expression network trained on a known field; (network, identity code, identity features).

    Target: the face region (z > 0.1, a smooth step 0.05 units wide) moves by
    z_ex[0] * FACE_TRANSLATION and scales about FACE_SCALING_CENTRE by 1 + z_ex[1] / 2;
    z_ex[2:] do nothing. 300 Adam steps on points in [-0.5, 0.5]^3, codes in [-0.2, 0.2]^4
    (final mean squared error ~1e-5 units^2).
    """
    identity, codes = toy_identity
    identity_code = codes[EXPRESSION_SUBJECT]
    with torch.no_grad():
        features = identity.identity_features(identity_code[None])
    torch.manual_seed(0)
    network = ExpressionNetwork(EXPRESSION_CONFIG, features.shape[1])
    optimiser = torch.optim.Adam(network.parameters(), lr=3e-3)
    generator = torch.Generator().manual_seed(1)
    for _ in range(300):
        points = torch.rand(8, 256, 3, generator=generator) - 0.5
        expression_codes = (torch.rand(8, 4, generator=generator) - 0.5) * 0.4
        face = torch.sigmoid((points[..., 2:] - 0.1) / 0.05)
        target = face * (
            expression_codes[:, None, :1] * FACE_TRANSLATION
            + expression_codes[:, None, 1:2] * 0.5 * (points - FACE_SCALING_CENTRE)
        )
        loss = (network(points, expression_codes, features.expand(8, -1)) - target).square().sum(dim=-1).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    network.zero_grad(set_to_none=True)
    return network, identity_code, features


def deformed_front(identity, identity_code, expression, features) -> tuple[torch.Tensor, torch.Tensor]:
    """(canonical, observed): subject EXPRESSION_SUBJECT's front level-set points and the
    same points deformed by the expression network at TRUE_EXPRESSION, (N, 3) each."""
    canonical = level_set_points(
        identity, identity_code, front_directions(OBSERVED_POINTS, seed=2) * RADII[EXPRESSION_SUBJECT]
    )
    with torch.no_grad():
        observed = expression.deform(canonical[None], TRUE_EXPRESSION[None], features)[0]
    return canonical, observed


def test_expression_fit_recovers_a_known_face_deformation(toy_identity, face_expression):
    """Observed: subject 1's front surface deformed by the network at TRUE_EXPRESSION
    (mean displacement 0.056 units). Fitted from the zero code, 150 steps.

    Measured: mean |SDF_id(x_c)| of the observed points 0.033 at the zero code -> 2.3e-5
    after the fit (roots re-solved with 30 Newton iterations); code (0.1199, 0.1497,
    0.0005, -0.0017) vs (0.12, 0.15, 0, 0); canonical points within 6.2e-5 units of the
    true ones.
    """
    identity, _ = toy_identity
    network, identity_code, features = face_expression
    canonical, observed = deformed_front(identity, identity_code, network, features)
    assert (observed - canonical).norm(dim=1).mean() > 0.04

    params = fit_params(expression_steps=150)
    fit = fit_expression(identity, identity_code, network, observed, torch.zeros(4), params)

    assert fit.code.shape == (4,) and len(fit.losses) == 150
    assert all(parameter.grad is None for parameter in network.parameters())
    roots = invert_deformation(network, observed[None], fit.code[None], features, iterations=30)[0]
    final_error = mean_abs_sdf(identity, roots, identity_code)
    assert fit.losses[0] > 0.02 and final_error < fit.losses[0] / 100, (fit.losses[0], final_error)
    torch.testing.assert_close(fit.code, TRUE_EXPRESSION, atol=0.01, rtol=0.0)
    assert (roots - canonical).norm(dim=1).max() < 1e-3


def test_npm_without_anchors_fits_with_the_same_code():
    """NPM (global member only, D = 12): empty local and symmetry terms. An untrained
    network (a sphere of radius 0.35) fitted to 200 front points of radius 0.40, 100 steps.

    Measured: mean |SDF| 0.029 -> 0.0073.
    """
    torch.manual_seed(0)
    layout = choose_anchors(np.zeros((3, 3)), np.ones(3, dtype=bool), 1, True)
    network = IdentityNetwork(SMALL_NETWORK, layout, np.zeros((0, 3)))
    assert network.anchor_count == 0 and len(network.symmetry_pairs()[0]) == 0
    points = front_directions(200, seed=6) * 0.40
    fit = fit_identity(network, points, torch.zeros(network.code_dim), fit_params(identity_steps=100))
    assert fit.losses[0] > 0.02 and mean_abs_sdf(network, points, fit.code) < fit.losses[0] / 2


def test_strong_regularisation_keeps_a_few_point_fit_near_zero(toy_identity):
    """4 points of the largest sphere, zero start, 100 steps.

    Measured: without regularisation ||z|| 0.228 and the data term 0.063 -> 2.2e-4; with
    weight 100 on every term ||z|| 0.0044 and the data term only 0.063 -> 0.059. With the
    symmetry weight alone at 10, sum ||z_k - z_k*|| over the 5 mirror pairs 0.0030 vs 0.33
    unregularised, the points still fitted (data term 3.0e-4).
    """
    network, codes = toy_identity
    points = level_set_points(network, codes[3], front_directions(4, seed=3) * RADII[3])
    start = torch.zeros(network.code_dim)
    free = fit_params(
        identity_steps=100, global_regularisation=0.0, local_regularisation=0.0, symmetry_regularisation=0.0
    )
    free_fit = fit_identity(network, points, start, free)
    strong = free.model_copy(
        update={"global_regularisation": 100.0, "local_regularisation": 100.0, "symmetry_regularisation": 100.0}
    )
    strong_fit = fit_identity(network, points, start, strong)
    initial_error = free_fit.losses[0]
    assert free_fit.losses[-1] < initial_error / 10
    assert strong_fit.code.norm() < 0.01 and strong_fit.code.norm() < free_fit.code.norm() / 20
    assert strong_fit.losses[-1] > 0.8 * initial_error

    first, second = network.symmetry_pairs()
    assert len(first) == 5

    def asymmetry(code: torch.Tensor) -> float:
        _, local, _ = network.split_code(code[None])
        return float((local[0, first] - local[0, second]).norm(dim=1).sum())

    symmetric_fit = fit_identity(network, points, start, free.model_copy(update={"symmetry_regularisation": 10.0}))
    assert asymmetry(symmetric_fit.code) < asymmetry(free_fit.code) / 20
    assert symmetric_fit.losses[-1] < initial_error / 10


def test_a_diverging_fit_names_the_step(toy_identity, face_expression):
    network, codes = toy_identity
    expression, identity_code, _ = face_expression
    points = level_set_points(network, codes[0], front_directions(50, seed=4) * RADII[0])
    absurd = fit_params(identity_steps=10, expression_steps=10, learning_rate=1e30)
    # One halving after the first step: the message gives the rate of the failing step.
    halving = absurd.model_copy(update={"halve_at": [0.1]})
    with pytest.raises(ValueError, match=r"fit diverged: identity fit, step 2 of 10 \(learning rate 5e\+29\): loss is"):
        fit_identity(network, points, codes.mean(dim=0), halving)
    with pytest.raises(ValueError, match=r"fit diverged: expression fit, step 2 of 10 \(learning rate 1e\+30\)"):
        fit_expression(network, identity_code, expression, points, torch.zeros(4), absurd)


def test_nan_inside_the_networks_stops_the_fit_at_step_one(toy_identity, face_expression):
    """The sparse identity path drops members whose blend weight is NaN (NaN anchors or
    points): SDF 0 there, which reads as a perfect fit, or a torch.cat error when every
    point is affected. The per-step checks stop such fits at step 1 with the reason."""
    network, codes = toy_identity
    expression, identity_code, _ = face_expression
    points = level_set_points(network, codes[0], front_directions(50, seed=4) * RADII[0])
    params = fit_params(identity_steps=10, expression_steps=10)

    broken_identity = copy.deepcopy(network)
    with torch.no_grad():
        broken_identity.position_mlp[-1].bias[0] = float("nan")
    with pytest.raises(ValueError, match=r"identity fit, step 1 of 10 .*anchor positions are non-finite"):
        fit_identity(broken_identity, points, codes.mean(dim=0), params)
    with pytest.raises(ValueError, match="identity_code gives non-finite anchor positions"):
        fit_expression(broken_identity, identity_code, expression, points, torch.zeros(4), params)

    broken_expression = copy.deepcopy(expression)
    with torch.no_grad():
        broken_expression.output_layer.bias[0] = float("nan")
    with pytest.raises(ValueError, match=r"expression fit, step 1 of 10 .*canonical correspondences are non-finite"):
        fit_expression(network, identity_code, broken_expression, points, torch.zeros(4), params)


def test_non_finite_or_misshapen_inputs_are_rejected_before_fitting(toy_identity, face_expression):
    network, codes = toy_identity
    expression, identity_code, _ = face_expression
    points = level_set_points(network, codes[0], front_directions(20, seed=5) * RADII[0])
    points[7, 1] = float("nan")
    params = fit_params(identity_steps=5, expression_steps=5)
    with pytest.raises(ValueError, match=r"points: 1 of 20 are non-finite \(first at row 7\)"):
        fit_identity(network, points, codes.mean(dim=0), params)
    with pytest.raises(ValueError, match=r"points: 1 of 20 are non-finite \(first at row 7\)"):
        fit_expression(network, identity_code, expression, points, torch.zeros(4), params)
    with pytest.raises(ValueError, match=r"initial_code must be \(60,\)"):
        fit_identity(network, points[:5], torch.zeros(59), params)
    with pytest.raises(ValueError, match="halve_at"):
        fit_params(halve_at=(0.5, 1.0))


def test_fits_on_random_point_subsets_recover_the_same_answers(toy_identity, face_expression):
    """batch_points = 60 of the 300 observed points per step: the identity fit still
    reaches the points (mean |SDF| over all 300, not only the last subset) and the
    expression fit still finds TRUE_EXPRESSION; the subsets are reproducible from the seed.
    """
    network, codes = toy_identity
    target_code = codes[0]
    points = level_set_points(network, target_code, front_directions(OBSERVED_POINTS, seed=0) * RADII[0])
    params = fit_params(identity_steps=200, expression_steps=150, batch_points=60)

    fit = fit_identity(network, points, codes.mean(dim=0), params, seed=3)
    again = fit_identity(network, points, codes.mean(dim=0), params, seed=3)
    full = fit_identity(network, points, codes.mean(dim=0), params.model_copy(update={"batch_points": 0}), seed=3)
    torch.testing.assert_close(fit.code, again.code, rtol=0.0, atol=0.0)
    assert not torch.equal(fit.code, full.code)
    mean_error = mean_abs_sdf(network, points, codes.mean(dim=0))
    assert mean_abs_sdf(network, points, fit.code) < mean_error / 20

    identity, _ = toy_identity
    expression, identity_code, features = face_expression
    _, observed = deformed_front(identity, identity_code, expression, features)
    expression_fit = fit_expression(identity, identity_code, expression, observed, torch.zeros(4), params, seed=3)
    torch.testing.assert_close(expression_fit.code, TRUE_EXPRESSION, atol=0.01, rtol=0.0)


def test_batch_points_must_be_non_negative():
    with pytest.raises(ValueError, match="batch_points"):
        fit_params(batch_points=-1)


def test_the_pose_correction_is_the_similarity_it_reports():
    generator = torch.Generator().manual_seed(0)
    centre = torch.randn(3, generator=generator, dtype=torch.float64)
    pose = _PoseCorrection(centre, offset=5)
    packed = torch.randn(12, generator=generator, dtype=torch.float64) * 0.3
    points = torch.randn(50, 3, generator=generator, dtype=torch.float64)
    similarity = pose.similarity(packed)
    np.testing.assert_allclose(similarity.apply(points.numpy()), pose.apply(packed, points).numpy(), atol=1e-12)
    np.testing.assert_allclose(similarity.rotation @ similarity.rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(similarity.rotation) > 0 and similarity.scale == pytest.approx(float(np.exp(packed[5])))
    # The start (zeros after the codes) is no correction at all.
    start = pose.extend(torch.randn(5, dtype=torch.float64))
    np.testing.assert_allclose(pose.apply(start, points).numpy(), points.numpy(), atol=1e-12)
