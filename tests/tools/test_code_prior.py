"""The code-prior experiment's parts: the training codes' span, and a fit confined to it
that fits the zero set of a code of the span."""

from __future__ import annotations

import numpy as np
import torch

from nphm_core.evaluation.config import EvaluateParams
from nphm_core.models.anchors import choose_anchors
from nphm_core.models.config import IdentityModelParams
from nphm_core.models.identity_network import IdentityNetwork
from tools.code_prior import fit_in_span, span_basis


def test_the_span_holds_every_training_code_with_unit_spread_coefficients():
    codes = torch.randn(7, 20, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    mean, basis = span_basis(codes)
    assert basis.shape == (20, 6)
    alpha = torch.linalg.lstsq(basis, (codes - mean).T).solution  # (6, 7)
    np.testing.assert_allclose((mean + (basis @ alpha).T).numpy(), codes.numpy(), atol=1e-10)
    np.testing.assert_allclose(alpha.std(dim=1).numpy(), np.ones(6), rtol=1e-8)


def test_a_fit_in_the_span_fits_the_zero_set_of_a_code_of_the_span():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(400, 3))
    sphere = 0.4 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    layout = choose_anchors(sphere, sphere[:, 2] > 0.0, 4, False, face=sphere[:, 2] > 0.2)
    network = IdentityNetwork(IdentityModelParams(anchors=4, symmetric=False, hidden=16, global_dim=4, local_dim=4, pos_hidden=8), layout, layout.template_positions)
    for parameter in network.parameters():
        parameter.requires_grad_(False)
    codes = 0.3 * torch.randn(5, network.code_dim, generator=torch.Generator().manual_seed(1))
    mean, basis = span_basis(codes)
    target = codes[2]
    # points on the target code's zero set: a sphere's points pulled along the SDF gradient
    points = torch.as_tensor(sphere, dtype=torch.float32).clone()
    for _ in range(20):
        points.requires_grad_(True)
        sdf = network(points[None], target[None])[0]
        (gradient,) = torch.autograd.grad(sdf.sum(), points)
        points = (points - sdf[:, None] * gradient / gradient.square().sum(dim=1, keepdim=True)).detach()
    params = EvaluateParams.model_validate({"fit": {"identity_steps": 150, "learning_rate": 0.05, "batch_points": 400}})
    fitted = fit_in_span(network, points, mean, basis, params, span_weight=1e-6, residual_weight=10.0, seed=0)
    start_error = float(network(points[None], mean[None]).abs().mean())
    fitted_error = float(network(points[None], fitted[None]).abs().mean())
    assert fitted_error < 0.2 * start_error
