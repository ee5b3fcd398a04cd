"""A Softplus MLP's output and its input gradient, with a hand-written backward of both.

The identity network's training loss uses the SDF's spatial gradient (eikonal and
normal terms), so autograd would differentiate the gradient: a double backward that
builds several graph nodes and element-wise kernels per layer (Softplus' backward, its
backward-of-backward, sigmoid and its backward, products). Here one autograd Function
computes, for an MLP of L Softplus layers (z_l its pre-activations, s_l = sigma(beta z_l)
the Softplus' slope, s'_l = beta s_l (1 - s_l) its derivative):

    h_0 = softplus(z_0),  z_l = base_l + h_{l-1} W_l,  h_l = softplus(z_l),  y = h_{L-1} w + b
    d_{L-1} = w^T * s_{L-1},   d_{l-1} = (d_l W_l^T) * s_{l-1}     (d_l = dy / dz_l)

and returns y and the two d's the caller needs (at the first layer and at the skip
layer, whose base is a per-row input). Its backward is the adjoint of both chains at
once, with the products that autograd would keep apart folded together
(q_l = e_l s_l (1 - s_l) saved, e_l = d_{l+1} W_{l+1}^T): per layer two accumulated matrix
products for W_l's gradient and three element-wise passes. It is the same arithmetic
as autograd's double backward (``tests/models/test_softplus_mlp.py`` compares both and
runs ``gradcheck``), not an approximation.

Softplus here is torch's with threshold 20 (linear above beta z = 20), and the slopes
follow it: s = 1 and s' = 0 there, as autograd's derivatives of that Softplus are.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

SOFTPLUS_THRESHOLD = 20.0
"""torch's default: Softplus is the identity where beta z exceeds it."""


def softplus_mlp_with_input_gradient(
    first: torch.Tensor,
    skip: torch.Tensor,
    weights: list[torch.Tensor],
    biases: list[torch.Tensor | None],
    out_weight: torch.Tensor,
    out_bias: torch.Tensor,
    skip_layer: int,
    beta: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """y and dy / d(first), dy / d(skip) of the MLP above, differentiable once.

    Args:
        first: (R, H) pre-activation of layer 0.
        skip: (R, H) the skip layer's base, added to h W there (its bias and input
            columns already applied by the caller).
        weights: W_1 .. W_{L-1}, each (H, H) (the skip layer's: the columns acting on h,
            any scale of the caller folded in).
        biases: b_1 .. b_{L-1}, each (H,), ``None`` at ``skip_layer``.
        out_weight: (H, 1); out_bias: (1,).
        skip_layer: index l in 1 .. L-1 of the layer whose base is ``skip``.
        beta: Softplus sharpness.

    Returns:
        y (R, 1), dy / d(first) (R, H), dy / d(skip) (R, H), same dtype as ``first``.
    """
    if len(weights) != len(biases) or not 1 <= skip_layer <= len(weights):
        raise ValueError(f"skip_layer {skip_layer} outside 1..{len(weights)} or weights and biases differ in count")
    if biases[skip_layer - 1] is not None:
        raise ValueError("the skip layer's bias belongs in its base")
    plain_biases = [bias for bias in biases if bias is not None]
    return _SoftplusMLPGradient.apply(
        first, skip, out_weight, out_bias, skip_layer, float(beta), len(weights), *weights, *plain_biases
    )


def _slope(pre_activation: torch.Tensor, beta: float) -> torch.Tensor:
    """s = sigma(beta z) in one pass, with torch's threshold (s = 1 above it)."""
    one = pre_activation.new_ones(()).expand_as(pre_activation)
    return torch.ops.aten.softplus_backward(one, pre_activation, beta, SOFTPLUS_THRESHOLD)


class _SoftplusMLPGradient(torch.autograd.Function):
    @staticmethod
    def forward(ctx, first, skip, out_weight, out_bias, skip_layer, beta, depth, *params):
        weights = params[:depth]
        plain_biases = iter(params[depth:])
        activations, slopes = [], []
        pre_activation = first
        for layer in range(depth + 1):
            if layer:
                base = skip if layer == skip_layer else next(plain_biases)
                pre_activation = torch.addmm(base, activations[-1], weights[layer - 1])
            activations.append(F.softplus(pre_activation, beta, SOFTPLUS_THRESHOLD))
            slopes.append(_slope(pre_activation, beta))
        output = torch.addmm(out_bias, activations[-1], out_weight)
        # The gradient chain: d_l = e_l * s_l with e_{L-1} = w^T, e_l = d_{l+1} W_{l+1}^T.
        chain_in = out_weight.T.expand_as(slopes[-1])
        deltas, products = [None] * (depth + 1), [None] * (depth + 1)
        for layer in range(depth, -1, -1):
            if layer < depth:
                chain_in = deltas[layer + 1] @ weights[layer].T
            deltas[layer] = chain_in * slopes[layer]
            # e_l s_l (1 - s_l) in one pass; beta joins where it is used.
            products[layer] = torch.ops.aten.sigmoid_backward(chain_in, slopes[layer])
        ctx.skip_layer, ctx.depth, ctx.beta = skip_layer, depth, beta
        ctx.save_for_backward(out_weight, *weights, *activations, *slopes, *deltas, *products)
        return output, deltas[0], deltas[skip_layer]

    @staticmethod
    @once_differentiable
    def backward(ctx, output_grad, first_delta_grad, skip_delta_grad):
        depth, skip_layer, beta = ctx.depth, ctx.skip_layer, ctx.beta
        saved = ctx.saved_tensors
        out_weight, weights = saved[0], saved[1 : depth + 1]
        layers = depth + 1
        activations, slopes, deltas, products = (
            saved[depth + 1 + i * layers : depth + 1 + (i + 1) * layers] for i in range(4)
        )
        weight_grads = [torch.zeros_like(weight) for weight in weights]
        # Adjoint of the gradient chain, from d_0 up: bar e_l = bar d_l * s_l feeds
        # bar d_{l+1} and W_{l+1}; bar d_l * q_l is its share of bar z_l.
        delta_grad = first_delta_grad
        chain_grads = [None] * layers
        for layer in range(layers):
            if layer == skip_layer:
                delta_grad = delta_grad + skip_delta_grad
            chain_grads[layer] = delta_grad
            if layer < depth:
                chain_in_grad = delta_grad * slopes[layer]
                weight_grads[layer].addmm_(chain_in_grad.T, deltas[layer + 1])
                delta_grad = chain_in_grad @ weights[layer]
        out_weight_grad = (chain_grads[depth] * slopes[depth]).sum(dim=0)[:, None]
        out_weight_grad.addmm_(activations[depth].T, output_grad)
        out_bias_grad = output_grad.sum(dim=0)
        # Adjoint of the forward pass: bar z_l = bar h_l * s_l + bar d_l * q_l.
        activation_grad = output_grad @ out_weight.T
        skip_grad = None
        plain_bias_grads = []
        for layer in range(depth, -1, -1):
            pre_activation_grad = torch.mul(activation_grad, slopes[layer])
            pre_activation_grad.addcmul_(chain_grads[layer], products[layer], value=beta)
            if layer == 0:
                break
            if layer == skip_layer:
                skip_grad = pre_activation_grad
            else:
                plain_bias_grads.append(pre_activation_grad.sum(dim=0))
            weight_grads[layer - 1].addmm_(activations[layer - 1].T, pre_activation_grad)
            activation_grad = pre_activation_grad @ weights[layer - 1].T
        plain_bias_grads.reverse()
        return (
            pre_activation_grad, skip_grad, out_weight_grad, out_bias_grad, None, None, None,
            *weight_grads, *plain_bias_grads,
        )
