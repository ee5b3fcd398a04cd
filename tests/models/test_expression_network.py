import pytest
import torch

from nphm_core.models.config import PAPER_EXPRESSION, ExpressionModelParams
from nphm_core.models.expression_network import (
    ExpressionNetwork,
    canonical_points_with_gradient,
    invert_deformation,
)

TINY = ExpressionModelParams(expression_dim=4, identity_dim=3, hidden=24, layers=3, skip_layer=2)
TINY_IDENTITY_FEATURES = 6
TARGET_JACOBIAN_NORM = 0.3
"""Largest spectral norm of dF/dx the invertible test networks are scaled to (< 0.5)."""


def offset_jacobians(network, points, codes, identity) -> torch.Tensor:
    """(B, N, 3, 3) dF/dx by autograd, one backward per output component."""
    points = points.detach().requires_grad_(True)
    offsets = network(points, codes, identity)
    rows = [torch.autograd.grad(offsets[..., i].sum(), points, retain_graph=True)[0] for i in range(3)]
    return torch.stack(rows, dim=-2)


def invertible_network(dtype: torch.dtype, seed: int = 0):
    """A tiny network with a non-trivial, smooth, contractive deformation, and inputs for it.

    The last layer (near zero at init) gets random weights, then is rescaled so that
    ||dF/dx|| <= TARGET_JACOBIAN_NORM on a dense sample of the region used, which makes
    x + F(x) invertible there.
    """
    torch.manual_seed(seed)
    network = ExpressionNetwork(TINY, TINY_IDENTITY_FEATURES).to(dtype)
    codes = torch.randn(2, TINY.expression_dim, dtype=dtype)
    identity = torch.randn(2, TINY_IDENTITY_FEATURES, dtype=dtype)
    with torch.no_grad():
        network.output_layer.weight.normal_()
        network.output_layer.bias.normal_(std=0.05)
    probe = torch.rand(2, 4000, 3, dtype=dtype) * 1.6 - 0.8
    largest = torch.linalg.matrix_norm(offset_jacobians(network, probe, codes, identity), ord=2).max()
    with torch.no_grad():
        network.output_layer.weight.mul_(TARGET_JACOBIAN_NORM / largest)
    return network, codes, identity


def test_config_validation():
    with pytest.raises(ValueError, match="skip_layer"):
        ExpressionModelParams(layers=3, skip_layer=3)
    with pytest.raises(ValueError, match="skip_layer"):
        ExpressionModelParams(skip_layer=0)
    with pytest.raises(ValueError, match="hidden"):
        ExpressionModelParams(hidden=0)
    with pytest.raises(ValueError, match="softplus_beta"):
        ExpressionModelParams(softplus_beta=-1.0)
    with pytest.raises(ValueError, match="identity_features"):
        ExpressionNetwork(TINY, 0)


def test_reference_network_shapes_and_initial_deformation_is_small():
    torch.manual_seed(0)
    config = ExpressionModelParams(**PAPER_EXPRESSION)
    identity_features = 64 + 39 * 32 + 39 * 3
    network = ExpressionNetwork(config, identity_features)
    assert network.hidden_layers[0].in_features == 3 + 200 + 32
    assert network.hidden_layers[config.skip_layer].in_features == 512 + 235
    assert len(network.hidden_layers) == 6
    points = torch.rand(2, 300, 3) - 0.5
    codes = 0.1 * torch.randn(2, 200)
    identity = 0.1 * torch.randn(2, identity_features)
    assert network.compress(identity).shape == (2, 32)
    offsets = network(points, codes, identity)
    assert offsets.shape == (2, 300, 3) and offsets.dtype == torch.float32
    # ~1e-3 of a unit is 0.25 mm; the untrained field is almost the identity map.
    assert offsets.abs().max() < 5e-3
    torch.testing.assert_close(network.deform(points, codes, identity), points + offsets)


def test_forward_rejects_mismatched_shapes():
    network = ExpressionNetwork(TINY, TINY_IDENTITY_FEATURES)
    points = torch.zeros(2, 5, 3)
    with pytest.raises(ValueError, match="expression_codes"):
        network(points, torch.zeros(2, 5), torch.zeros(2, TINY_IDENTITY_FEATURES))
    with pytest.raises(ValueError, match="identity_features"):
        network(points, torch.zeros(2, 4), torch.zeros(2, 7))
    with pytest.raises(ValueError, match="points"):
        network(torch.zeros(2, 5, 2), torch.zeros(2, 4), torch.zeros(2, TINY_IDENTITY_FEATURES))


def test_codes_change_the_deformation_per_batch_item():
    network, codes, identity = invertible_network(torch.float32)
    points = (torch.rand(1, 50, 3) - 0.5).expand(2, -1, -1)
    offsets = network(points, codes, identity)
    assert (offsets[0] - offsets[1]).abs().max() > 1e-3
    # A batch item does not depend on the other items' codes.
    torch.testing.assert_close(network(points[:1], codes[:1], identity[:1]), offsets[:1])


def test_forward_gradients_match_finite_differences():
    torch.manual_seed(1)
    network = ExpressionNetwork(TINY, TINY_IDENTITY_FEATURES).double()
    with torch.no_grad():
        network.output_layer.weight.normal_()
    points = (torch.rand(2, 3, 3, dtype=torch.float64) - 0.5).requires_grad_(True)
    codes = torch.randn(2, TINY.expression_dim, dtype=torch.float64, requires_grad=True)
    identity = torch.randn(2, TINY_IDENTITY_FEATURES, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(network, (points, codes, identity), eps=1e-6, atol=1e-5)


def test_invert_deformation_finds_the_root():
    network, codes, identity = invertible_network(torch.float32)
    canonical = torch.rand(2, 500, 3) - 0.5
    with torch.no_grad():
        offsets = network(canonical, codes, identity)
        observed = canonical + offsets
    # The deformation is far from trivial (mean offset ~tens of mm).
    assert offsets.norm(dim=-1).mean() > 0.02
    roots = invert_deformation(network, observed, codes, identity)
    assert not roots.requires_grad
    with torch.no_grad():
        residual = roots + network(roots, codes, identity) - observed
    assert residual.norm(dim=-1).max() < 1e-5
    # Contractive field: the root is unique, so it is the point we started from.
    assert (roots - canonical).norm(dim=-1).max() < 1e-4


def test_invert_deformation_under_no_grad_and_with_an_initial_guess():
    network, codes, identity = invertible_network(torch.float64)
    canonical = torch.rand(2, 40, 3, dtype=torch.float64) - 0.5
    observed = network.deform(canonical, codes, identity).detach()
    with torch.no_grad():
        roots = invert_deformation(network, observed, codes, identity, tolerance=1e-12)
    torch.testing.assert_close(roots, canonical, atol=1e-10, rtol=0)
    # Newton converges quadratically: 4 steps suffice where a fixed-point iteration
    # (contraction 0.3) would still be ~1e-2 away.
    few_steps = invert_deformation(network, observed, codes, identity, iterations=4, tolerance=0.0)
    torch.testing.assert_close(few_steps, canonical, atol=1e-10, rtol=0)
    # Starting at the root, no step is taken.
    again = invert_deformation(network, observed, codes, identity, iterations=0, initial=canonical)
    torch.testing.assert_close(again, canonical, atol=0, rtol=0)
    with pytest.raises(ValueError, match="initial"):
        invert_deformation(network, observed, codes, identity, initial=canonical[:, :5])


def fitted_roots(network, observed, codes, identity) -> torch.Tensor:
    return invert_deformation(network, observed, codes, identity, iterations=50, tolerance=1e-13)


@pytest.mark.parametrize("wrt", ["expression_codes", "identity_features", "observed_points"])
def test_implicit_gradient_matches_finite_differences(wrt):
    network, codes, identity = invertible_network(torch.float64, seed=3)
    observed = network.deform(torch.rand(2, 6, 3, dtype=torch.float64) - 0.5, codes, identity).detach()
    inputs = {"expression_codes": codes, "identity_features": identity, "observed_points": observed}
    weights = torch.randn(2, 6, 3, dtype=torch.float64)

    def loss_of_root(values: dict) -> torch.Tensor:
        roots = fitted_roots(
            network, values["observed_points"], values["expression_codes"], values["identity_features"]
        )
        return (weights * roots).sum()

    variable = inputs[wrt].clone().requires_grad_(True)
    attached_inputs = {**inputs, wrt: variable}
    roots = fitted_roots(network, observed, codes, identity)
    attached = canonical_points_with_gradient(
        network, roots, attached_inputs["observed_points"], attached_inputs["expression_codes"],
        attached_inputs["identity_features"],
    )
    torch.testing.assert_close(attached, roots, atol=0, rtol=0)
    (implicit_gradient,) = torch.autograd.grad((weights * attached).sum(), variable)

    step = 1e-6
    finite_difference = torch.zeros_like(variable)
    flat_difference = finite_difference.view(-1)
    for index in range(variable.numel()):
        shifted = inputs[wrt].clone().view(-1)
        shifted[index] += step
        plus = loss_of_root({**inputs, wrt: shifted.view_as(variable)})
        shifted[index] -= 2 * step
        minus = loss_of_root({**inputs, wrt: shifted.view_as(variable)})
        flat_difference[index] = (plus - minus) / (2 * step)
    assert implicit_gradient.abs().max() > 1e-3
    torch.testing.assert_close(implicit_gradient, finite_difference, rtol=1e-6, atol=1e-8)


def test_implicit_gradient_reaches_network_parameters():
    network, codes, identity = invertible_network(torch.float64, seed=4)
    observed = network.deform(torch.rand(2, 6, 3, dtype=torch.float64) - 0.5, codes, identity).detach()
    weights = torch.randn(2, 6, 3, dtype=torch.float64)
    roots = fitted_roots(network, observed, codes, identity)
    attached = canonical_points_with_gradient(network, roots, observed, codes, identity)
    (weights * attached).sum().backward()
    assert network.output_layer.weight.grad.abs().max() > 0
    assert network.identity_compression.weight.grad.abs().max() > 0

    bias = network.output_layer.bias
    step = 1e-6
    finite_difference = torch.zeros_like(bias)
    for index in range(bias.numel()):
        values = []
        for sign in (1.0, -1.0):
            with torch.no_grad():
                bias[index] += sign * step
            values.append((weights * fitted_roots(network, observed, codes, identity)).sum())
            with torch.no_grad():
                bias[index] -= sign * step
        finite_difference[index] = (values[0] - values[1]) / (2 * step)
    torch.testing.assert_close(bias.grad, finite_difference, rtol=1e-6, atol=1e-8)

    with torch.no_grad():
        assert not canonical_points_with_gradient(network, roots, observed, codes, identity).requires_grad
