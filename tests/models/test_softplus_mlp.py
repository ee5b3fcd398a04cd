"""The hand-written Softplus MLP gradient op against autograd's double backward."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from nphm_core.models.softplus_mlp import softplus_mlp_with_input_gradient

BETA = 100.0


def make_inputs(rows: int, width: int, depth: int, skip_layer: int, seed: int = 0, scale: float = 1.0):
    """Random pre-activations, skip base and parameters, float64, all requiring grad."""
    generator = torch.Generator().manual_seed(seed)

    def draw(*shape, std):
        return (std * torch.randn(*shape, generator=generator, dtype=torch.float64)).requires_grad_(True)

    first = draw(rows, width, std=0.02 * scale)
    skip = draw(rows, width, std=0.02 * scale)
    weights = [draw(width, width, std=width**-0.5) for _ in range(depth)]
    biases = [None if layer == skip_layer else draw(width, std=0.01) for layer in range(1, depth + 1)]
    out_weight, out_bias = draw(width, 1, std=width**-0.5), draw(1, std=0.1)
    return first, skip, weights, biases, out_weight, out_bias


def autograd_reference(first, skip, weights, biases, out_weight, out_bias, skip_layer, beta):
    """The same MLP by autograd: y, then dy / d(first) and dy / d(skip) with create_graph."""
    hidden = F.softplus(first, beta)
    for layer, (weight, bias) in enumerate(zip(weights, biases), start=1):
        base = skip if layer == skip_layer else bias
        hidden = F.softplus(base + hidden @ weight, beta)
    output = hidden @ out_weight + out_bias
    first_grad, skip_grad = torch.autograd.grad(output.sum(), (first, skip), create_graph=True)
    return output, first_grad, skip_grad


def loss_of(outputs, probes):
    """A scalar that weighs every output by a fixed random probe (so every adjoint path is used)."""
    return sum((output * probe).sum() for output, probe in zip(outputs, probes))


def leaves(first, skip, weights, biases, out_weight, out_bias):
    return [first, skip, *weights, *(bias for bias in biases if bias is not None), out_weight, out_bias]


@pytest.mark.parametrize(("depth", "skip_layer"), [(3, 2), (3, 1), (2, 2), (5, 3)])
@pytest.mark.parametrize("scale", [1.0, 30.0])
def test_matches_autograd_double_backward(depth, skip_layer, scale):
    # scale 30 puts many pre-activations past Softplus' linear threshold (beta z > 20).
    inputs = make_inputs(64, 12, depth, skip_layer, scale=scale)
    explicit = softplus_mlp_with_input_gradient(*inputs, skip_layer, BETA)
    reference = autograd_reference(*inputs, skip_layer, BETA)
    for value, expected in zip(explicit, reference):
        torch.testing.assert_close(value, expected, rtol=1e-10, atol=1e-12)
    generator = torch.Generator().manual_seed(1)
    probes = [torch.randn(value.shape, generator=generator, dtype=torch.float64) for value in explicit]
    explicit_grads = torch.autograd.grad(loss_of(explicit, probes), leaves(*inputs))
    reference_grads = torch.autograd.grad(loss_of(reference, probes), leaves(*inputs))
    for explicit_grad, reference_grad in zip(explicit_grads, reference_grads):
        torch.testing.assert_close(explicit_grad, reference_grad, rtol=1e-9, atol=1e-10)
    if scale > 1.0:
        beyond = (BETA * inputs[0].detach()).abs() > 20.0
        assert beyond.float().mean() > 0.1


def test_gradcheck():
    first, skip, weights, biases, out_weight, out_bias = make_inputs(6, 5, 3, 2, seed=2)

    def function(first, skip, weight, out_weight):
        replaced = [weight, *weights[1:]]
        return softplus_mlp_with_input_gradient(first, skip, replaced, biases, out_weight, out_bias, 2, BETA)

    assert torch.autograd.gradcheck(function, (first, skip, weights[0], out_weight), eps=1e-7, atol=1e-6)


def test_unused_outputs_need_no_gradient():
    inputs = make_inputs(16, 8, 3, 2)
    output, _, skip_grad = softplus_mlp_with_input_gradient(*inputs, 2, BETA)
    reference = autograd_reference(*inputs, 2, BETA)
    explicit_grads = torch.autograd.grad((output.sum() + skip_grad.square().sum()), leaves(*inputs))
    reference_grads = torch.autograd.grad(reference[0].sum() + reference[2].square().sum(), leaves(*inputs))
    for explicit_grad, reference_grad in zip(explicit_grads, reference_grads):
        torch.testing.assert_close(explicit_grad, reference_grad, rtol=1e-9, atol=1e-10)


def test_rejects_a_bias_on_the_skip_layer():
    first, skip, weights, biases, out_weight, out_bias = make_inputs(4, 4, 3, 2)
    biases[1] = torch.zeros(4, dtype=torch.float64)
    with pytest.raises(ValueError, match="skip layer's bias"):
        softplus_mlp_with_input_gradient(first, skip, weights, biases, out_weight, out_bias, 2, BETA)
