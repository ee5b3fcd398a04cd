"""NPHM expression model: a forward deformation field from the canonical to the posed space.

Paper sec. 4.2: a point x of the canonical (neutral, open-mouth) head moves to

    x_posed = x + F_ex(x, z_ex, z_id_hat),    z_id_hat = W [z_glob, z_1..z_K, a_1..a_K],

where z_ex is the expression code and W one linear layer compressing the identity
description (global and local identity codes plus anchor positions) to a short vector that
lets the deformation depend on the face shape. F_ex is an MLP with a skip connection and
Softplus(beta=100) activations. All points are in the NPHM canonical frame, NPHM units
(1 unit = 250 mm).

Fitting to an observation needs the inverse: the canonical point x_c whose image is an
observed point, x_c + F_ex(x_c) = x_obs. :func:`invert_deformation` finds it by Newton's
method per point, and :func:`canonical_points_with_gradient` attaches the gradient of the
root with respect to codes and weights through the implicit function theorem, so that the
iterations themselves never need to be differentiated.
"""
from __future__ import annotations

import logging
import math

import torch

from nphm_core.models.config import ExpressionModelParams

logger = logging.getLogger(__name__)

OUTPUT_INIT_RANGE = 1e-4
"""Half-width of the uniform init of the last layer's weights: the initial deformation is ~0."""


class ExpressionNetwork(torch.nn.Module):
    """Forward deformation field F_ex(x, z_ex, W identity_features) of the NPHM expression model.

    Args:
        config: the ``nphm.expression`` (or ``npm.expression``) section: network sizes.
        identity_features: length F of the flattened identity description
            [z_glob, z_1..z_K, a_1..a_K] that W compresses (>= 1).
    """

    def __init__(self, config: ExpressionModelParams, identity_features: int):
        super().__init__()
        if not isinstance(identity_features, int) or identity_features < 1:
            raise ValueError(f"identity_features must be a positive int, got {identity_features!r}")
        self.config = config
        self.identity_feature_count = identity_features
        self.identity_compression = torch.nn.Linear(identity_features, config.identity_dim)
        in_widths = [config.input_dim] + [config.hidden] * (config.layers - 1)
        in_widths[config.skip_layer] += config.input_dim
        self.hidden_layers = torch.nn.ModuleList(torch.nn.Linear(width, config.hidden) for width in in_widths)
        self.activation = torch.nn.Softplus(beta=config.softplus_beta)
        self.output_layer = torch.nn.Linear(config.hidden, 3)
        torch.nn.init.uniform_(self.output_layer.weight, -OUTPUT_INIT_RANGE, OUTPUT_INIT_RANGE)
        torch.nn.init.zeros_(self.output_layer.bias)

    def compress(self, identity_features: torch.Tensor) -> torch.Tensor:
        """z_id_hat = W identity_features: (B, F) -> (B, identity_dim), same dtype."""
        if identity_features.ndim != 2 or identity_features.shape[1] != self.identity_feature_count:
            raise ValueError(
                f"identity_features must be (B, {self.identity_feature_count}), got {tuple(identity_features.shape)}"
            )
        return self.identity_compression(identity_features)

    def forward(
        self, points: torch.Tensor, expression_codes: torch.Tensor, identity_features: torch.Tensor
    ) -> torch.Tensor:
        """Offsets that carry canonical points to the posed expression.

        Args:
            points: (B, N, 3) float canonical points, NPHM frame and units.
            expression_codes: (B, expression_dim) one code per batch item.
            identity_features: (B, F) flattened identity description per batch item.

        Returns:
            (B, N, 3) offsets in NPHM units; posed points are ``points + offsets``.
        """
        if points.ndim != 3 or points.shape[2] != 3:
            raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
        batch, count = points.shape[:2]
        if expression_codes.shape != (batch, self.config.expression_dim):
            raise ValueError(
                f"expression_codes must be ({batch}, {self.config.expression_dim}), got {tuple(expression_codes.shape)}"
            )
        if identity_features.shape[0] != batch:
            raise ValueError(f"identity_features must have batch size {batch}, got {tuple(identity_features.shape)}")
        compressed_identity = self.compress(identity_features)
        network_input = torch.cat(
            [
                points,
                expression_codes[:, None, :].expand(batch, count, -1),
                compressed_identity[:, None, :].expand(batch, count, -1),
            ],
            dim=-1,
        )
        activations = network_input
        for index, layer in enumerate(self.hidden_layers):
            if index == self.config.skip_layer:
                activations = torch.cat([activations, network_input], dim=-1)
            activations = self.activation(layer(activations))
        return self.output_layer(activations)

    def deform(
        self, points: torch.Tensor, expression_codes: torch.Tensor, identity_features: torch.Tensor
    ) -> torch.Tensor:
        """(B, N, 3) posed points ``points + forward(points, ...)``, NPHM frame and units."""
        return points + self.forward(points, expression_codes, identity_features)


def _offsets_at(
    network: ExpressionNetwork, points: torch.Tensor, expression_codes: torch.Tensor, identity_features: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(points as a leaf that requires grad, offsets there with their graph), for :func:`_point_jacobians`."""
    leaf = points.detach().requires_grad_(True)
    return leaf, network(leaf, expression_codes, identity_features)


def _point_jacobians(leaf: torch.Tensor, offsets: torch.Tensor, keep_graph: bool) -> torch.Tensor:
    """(B, N, 3, 3) per-point Jacobians dF_i/dx_j of ``offsets`` w.r.t. ``leaf``, detached.

    Each point's offset depends only on its own coordinates, so the gradient of the sum of
    component i over all points gives row i of every point's Jacobian: 3 backward passes
    for all points instead of one per point.
    """
    rows = [
        torch.autograd.grad(offsets[..., i].sum(), leaf, retain_graph=keep_graph or i < 2)[0] for i in range(3)
    ]
    return torch.stack(rows, dim=-2)


def _inverse_jacobians(offset_jacobians: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) inverses of J = I + dF/dx; identity where J is singular or non-finite.

    The identity fallback turns a Newton step into a plain fixed-point step for that point.
    """
    eye = torch.eye(3, dtype=offset_jacobians.dtype, device=offset_jacobians.device)
    inverses, info = torch.linalg.inv_ex(eye + offset_jacobians)
    bad = (info != 0) | ~torch.isfinite(inverses).all(dim=(-2, -1))
    if bad.any():
        logger.debug("%d singular deformation Jacobians replaced by the identity", int(bad.sum()))
        inverses = torch.where(bad[..., None, None], eye, inverses)
    return inverses


def _check_observed(observed_points: torch.Tensor, name: str = "observed_points") -> None:
    if observed_points.ndim != 3 or observed_points.shape[2] != 3:
        raise ValueError(f"{name} must be (B, N, 3), got {tuple(observed_points.shape)}")


def invert_deformation(
    network: ExpressionNetwork,
    observed_points: torch.Tensor,
    expression_codes: torch.Tensor,
    identity_features: torch.Tensor,
    iterations: int = 20,
    tolerance: float = 1e-6,
    initial: torch.Tensor | None = None,
) -> torch.Tensor:
    """Canonical points x_c with x_c + F_ex(x_c) = x_obs, by Newton's method per point.

    Newton with the exact 3x3 Jacobian J = I + dF/dx (3 backward passes per iteration for
    all points at once) rather than Broyden's rank-one updates: it converges quadratically
    from the usual start and needs no line search or Jacobian-estimate reset heuristics; the
    extra backward passes are cheap next to the many iterations Broyden may need. Points that
    have converged are frozen, and each point returns its best iterate (lowest residual), so
    a point that fails to converge does not end on a diverged step.

    Args:
        network: the deformation field.
        observed_points: (B, N, 3) posed points, NPHM frame and units.
        expression_codes: (B, expression_dim).
        identity_features: (B, F).
        iterations: maximum number of Newton steps.
        tolerance: stop when every point's residual norm ||x_c + F(x_c) - x_obs|| is at most
            this (NPHM units).
        initial: optional (B, N, 3) start; default x_obs - F(x_obs).

    Returns:
        (B, N, 3) canonical points, detached from any graph (see
        :func:`canonical_points_with_gradient` for their gradients).
    """
    _check_observed(observed_points)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    observed = observed_points.detach()
    codes, identity = expression_codes.detach(), identity_features.detach()
    if initial is None:
        with torch.no_grad():
            estimate = observed - network(observed, codes, identity)
    else:
        if initial.shape != observed.shape:
            raise ValueError(f"initial must have shape {tuple(observed.shape)}, got {tuple(initial.shape)}")
        estimate = initial.detach().clone()

    best = estimate
    best_residual = torch.full(observed.shape[:2], math.inf, dtype=observed.dtype, device=observed.device)
    steps = 0
    with torch.enable_grad():
        for steps in range(iterations + 1):
            leaf, offsets = _offsets_at(network, estimate, codes, identity)
            residual = estimate + offsets.detach() - observed
            residual_norm = torch.linalg.vector_norm(residual, dim=-1)
            improved = residual_norm < best_residual
            best = torch.where(improved[..., None], estimate, best)
            best_residual = torch.where(improved, residual_norm, best_residual)
            converged = best_residual <= tolerance
            if bool(converged.all()) or steps == iterations:
                break
            inverse = _inverse_jacobians(_point_jacobians(leaf, offsets, keep_graph=False))
            newton_step = torch.einsum("bnij,bnj->bni", inverse, residual)
            estimate = torch.where(converged[..., None], best, estimate - newton_step)
    unconverged = int((~(best_residual <= tolerance)).sum())
    logger.debug(
        "inverted the deformation of %d points in %d Newton steps: max residual %.3g, %d above tolerance",
        best_residual.numel(), steps, float(best_residual.max()), unconverged,
    )
    return best.detach()


def canonical_points_with_gradient(
    network: ExpressionNetwork,
    canonical_points: torch.Tensor,
    observed_points: torch.Tensor,
    expression_codes: torch.Tensor,
    identity_features: torch.Tensor,
) -> torch.Tensor:
    """Roots of the deformation with their implicit gradient attached.

    Args:
        network: the deformation field.
        canonical_points: (B, N, 3) roots from :func:`invert_deformation` (no gradient needed).
        observed_points: (B, N, 3) the posed points they map to, NPHM frame and units.
        expression_codes: (B, expression_dim).
        identity_features: (B, F).

    Returns:
        (B, N, 3) tensor equal to ``canonical_points`` whose gradient with respect to
        expression codes, identity features, network parameters and observed points is
        that of the root, dx_c/dtheta = -J^-1 dF/dtheta (and dx_c/dx_obs = J^-1), with
        J = I + dF/dx at x_c. Without grad mode, ``canonical_points`` detached.
    """
    _check_observed(canonical_points, "canonical_points")
    if observed_points.shape != canonical_points.shape:
        raise ValueError(
            f"observed_points must have shape {tuple(canonical_points.shape)}, got {tuple(observed_points.shape)}"
        )
    if not torch.is_grad_enabled():
        return canonical_points.detach()
    leaf, offsets = _offsets_at(network, canonical_points, expression_codes, identity_features)
    inverse = _inverse_jacobians(_point_jacobians(leaf, offsets, keep_graph=True))
    # Implicit function theorem on g(x_c, theta) = x_c + F(x_c; theta) - x_obs = 0:
    # dx_c/dtheta = -J^-1 dg/dtheta. One Newton step x_c - J^-1 g(x_c, theta), with x_c and
    # J^-1 held constant, has exactly this derivative, since only g depends on theta (and on
    # x_obs). Subtracting g's value removes the step's (tiny, residual-sized) numerical
    # change, so the result equals canonical_points while keeping that derivative.
    constraint = leaf.detach() + offsets - observed_points
    correction = torch.einsum("bnij,bnj->bni", inverse, constraint - constraint.detach())
    return leaf.detach() - correction
