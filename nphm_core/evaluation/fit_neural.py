"""Fitting a trained neural head model (NPHM, NPM or the ImFace-style baseline) to a sparse
point cloud (paper sec. 5).

An unseen person is observed as a sparse, partial point cloud (a single frontal depth map)
in the canonical frame, NPHM units. The networks stay fixed; only latent codes move.

- Identity (:func:`fit_identity`): the code z_id = [z_glob, z_1..z_K, z_0] minimising

      mean_i |SDF(x_i; z_id)| + lambda_glob (||z_glob||^2 + ||z_0||^2)
          + lambda_loc sum_k ||z_k||^2 + lambda_sym sum_(k, k*) ||z_k - z_k*||^2,

  the observed points lying on the zero level set; the last sum runs over mirror-partner
  anchors. NPM (no anchors) is the same code with empty local and symmetry terms.
- Expression (:func:`fit_expression`): identity fixed, the code z_ex minimising

      mean_i |SDF_id(x_c,i)| + lambda_ex ||z_ex||^2,    x_c,i + F_ex(x_c,i; z_ex) = x_obs,i,

  i.e. the observed points pulled back to the canonical space must lie on the neutral
  surface. With a backward deformation (:func:`fit_backward_expression`) the pull-back
  is the network itself, x_c,i = x_obs,i + B(x_obs,i; z_ex), evaluated directly.
- Jointly (:func:`fit_jointly`, the reference's protocol for several scans of a person):
  the identity code and one expression code per posed scan together, the mean of every
  scan's data term plus both regularisers; the identity code then also moves the posed
  scans' canonical points (through the anchors and local codes the deformation sees). The roots x_c come from Newton's method (:func:`invert_deformation`, warm-started
  from the previous step's roots since the code changes little per step) and their gradient
  with respect to z_ex from the implicit function theorem
  (:func:`canonical_points_with_gradient`), so the iterations are never differentiated.

- Pose (``refine_pose`` of :func:`fit_identity` and :func:`fit_jointly`): a similarity
  correction of the observed points fitted with the codes, for observations whose
  similarity into the canonical frame is only an estimate (from a real scan's landmarks):
  x' = e^sigma R(omega) (x - c) + c + tau about the points' centroid c, the data term
  measured in the observation's frame (mean |SDF(x')| / e^sigma), so shrinking the points
  onto one surface point does not pay.

Both run Adam on the code alone (and the pose), the learning rate halving at given fractions of the
steps; each step may see a fresh random subset of the points (``batch_points``), which
makes a step's cost independent of the input's size at little loss, since the code has
far fewer unknowns than the points. They stop with ``ValueError`` as soon as the loss is non-finite. Non-finite points
are rejected up front, and non-finite anchors or canonical points are caught per step:
the identity network's sparse path drops members whose blend weight is NaN, so a NaN
point gets SDF 0 there, which would pass for a perfect fit.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Iterator

import torch

from nphm_core.evaluation.config import EvaluateFitParams
from nphm_core.geometry.similarity import Similarity
from nphm_core.models.expression_network import ExpressionNetwork, canonical_points_with_gradient, invert_deformation
from nphm_core.models.identity_network import IdentityNetwork

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class IdentityFit:
    """Result of :func:`fit_identity`.

    Attributes:
        code: (D,) fitted identity code [z_glob, z_1..z_K, z_0], detached, dtype and device
            of the initial code.
        losses: data term mean |SDF| (NPHM units) at the code before each step.
        seconds: wall time of the fit.
    """

    code: torch.Tensor
    losses: list[float]
    seconds: float
    pose: Similarity | None = None
    """With ``refine_pose``: the fitted correction, canonical frame -> canonical frame."""


@dataclasses.dataclass
class ExpressionFit:
    """Result of :func:`fit_expression`.

    Attributes:
        code: (d_ex,) fitted expression code, detached, dtype and device of the initial code.
        losses: data term mean |SDF_id(x_c)| (NPHM units) at the code before each step.
        seconds: wall time of the fit.
    """

    code: torch.Tensor
    losses: list[float]
    seconds: float


def identity_regulariser(network: IdentityNetwork, codes: torch.Tensor, params: EvaluateFitParams) -> torch.Tensor:
    """Code regularisers of the identity fit (global, local and symmetry terms).

    Args:
        network: the identity network (gives the code split and the mirror pairs).
        codes: (B, D) identity codes.
        params: the regularisation weights.

    Returns:
        (B,) lambda_glob (||z_glob||^2 + ||z_0||^2) + lambda_loc sum_k ||z_k||^2
        + lambda_sym sum_(k, k*) ||z_k - z_k*||^2.
    """
    glob, local, global_member = network.split_code(codes)
    first, second = network.symmetry_pairs()
    global_norm = glob.square().sum(dim=1) + global_member.square().sum(dim=1)
    local_norm = local.square().sum(dim=(1, 2))
    asymmetry = (local[:, first] - local[:, second]).square().sum(dim=(1, 2))
    return (
        params.global_regularisation * global_norm
        + params.local_regularisation * local_norm
        + params.symmetry_regularisation * asymmetry
    )


def fit_identity(
    network: IdentityNetwork,
    points: torch.Tensor,
    initial_code: torch.Tensor,
    params: EvaluateFitParams,
    seed: int = 0,
    refine_pose: bool = False,
) -> IdentityFit:
    """Identity code whose zero level set passes through the observed points.

    Args:
        network: trained identity network (NPHM, or NPM without anchors); left unchanged,
            no gradients are accumulated in its parameters.
        points: (N, 3) float observed points, canonical frame, NPHM units, on the device
            and with the dtype of the network.
        initial_code: (D,) start of the fit (usually the mean training code), same device.
        params: the ``evaluate.fit`` section: steps, learning rate and its halvings,
            regularisation weights, points per step.
        seed: seed of the random point subsets (``params.batch_points``).
        refine_pose: fit a similarity correction of the points with the code (see the
            module docstring); the data term is then in the points' frame.

    Returns:
        The fitted code (and pose), the data term per step and the wall time.

    Raises:
        ValueError: wrong shapes or non-finite inputs; "fit diverged: ..." (naming the
            step) when the loss or the anchor positions become non-finite.
    """
    _check_points(points)
    _check_code(initial_code, network.code_dim, "initial_code")
    observed = points.detach()
    subsets = _point_subsets(len(observed), params.batch_points, seed, observed.device)
    pose = _PoseCorrection(observed.mean(dim=0), network.code_dim) if refine_pose else None

    def loss(packed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        codes = packed[None, : network.code_dim]
        rows = next(subsets)
        # The sparse path drops members whose blend weight is NaN, so non-finite anchors
        # would give SDF 0 (a perfect fit) instead of NaN: check them explicitly.
        if not bool(torch.isfinite(network.anchor_positions(codes)).all()):
            raise FloatingPointError("anchor positions are non-finite")
        if pose is None:
            data = network(observed[rows][None], codes).abs().mean()
        else:
            data = network(pose.apply(packed, observed[rows])[None], codes).abs().mean() / pose.scale(packed)
        return data + identity_regulariser(network, codes, params)[0], data

    initial = initial_code if pose is None else pose.extend(initial_code)
    packed, losses, seconds = _minimise(loss, initial, params.identity_steps, params, "identity")
    return IdentityFit(
        code=packed[: network.code_dim], losses=losses, seconds=seconds,
        pose=None if pose is None else pose.similarity(packed),
    )


def fit_expression(
    identity: IdentityNetwork,
    identity_code: torch.Tensor,
    expression: ExpressionNetwork,
    points: torch.Tensor,
    initial_code: torch.Tensor,
    params: EvaluateFitParams,
    seed: int = 0,
) -> ExpressionFit:
    """Expression code whose deformation carries the neutral surface onto the observed points.

    Args:
        identity: trained identity network; fixed.
        identity_code: (D,) the person's identity code (e.g. from :func:`fit_identity`); fixed.
        expression: trained expression network; fixed.
        points: (N, 3) float observed (posed) points, canonical frame, NPHM units, on the
            device and with the dtype of the networks.
        initial_code: (d_ex,) start of the fit (usually zero), same device.
        params: the ``evaluate.fit`` section: steps, learning rate and its halvings,
            expression regularisation weight, Newton iterations and points per step.
        seed: seed of the random point subsets (``params.batch_points``).

    Returns:
        The fitted code, the data term per step and the wall time.

    Raises:
        ValueError: wrong shapes or non-finite inputs; "fit diverged: ..." (naming the
            step) when the loss or the canonical correspondences become non-finite.
    """
    def data_term(observed, identity_codes, identity_features):
        # Every point's latest root, the warm start of its next Newton search; before the
        # first step, x_obs - F(x_obs) at the initial code.
        with torch.no_grad():
            roots = observed - expression(observed[None], initial_code.detach()[None], identity_features)[0]

        def term(rows: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
            data, roots[rows] = _posed_data_term(
                identity, identity_codes, expression, observed[rows], codes, identity_features, roots[rows], params
            )
            return data

        return term

    return _fit_expression_code(
        identity, identity_code, expression, points, initial_code, params, seed, data_term, "expression"
    )


def fit_backward_expression(
    identity: IdentityNetwork,
    identity_code: torch.Tensor,
    backward: ExpressionNetwork,
    points: torch.Tensor,
    initial_code: torch.Tensor,
    params: EvaluateFitParams,
    seed: int = 0,
) -> ExpressionFit:
    """Expression code of a backward deformation whose posed SDF vanishes at the points.

    The ImFace-style fit: mean_i |SDF_id(x_i + B(x_i; z_ex))| + lambda_ex ||z_ex||^2, a
    direct evaluation at the observed points (no root finding); see
    :mod:`~nphm_core.models.backward_deformation`. Arguments, result and errors as
    :func:`fit_expression`, with ``backward`` the deformation from posed to canonical.
    """
    def data_term(observed, identity_codes, identity_features):
        def term(rows: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
            canonical = backward.deform(observed[rows][None], codes, identity_features)
            # As in fit_identity: a NaN point would get SDF 0 on the sparse path, not NaN.
            if not bool(torch.isfinite(canonical).all()):
                raise FloatingPointError("canonical points are non-finite")
            return identity(canonical, identity_codes).abs().mean()

        return term

    return _fit_expression_code(
        identity, identity_code, backward, points, initial_code, params, seed, data_term, "backward expression"
    )


@dataclasses.dataclass
class JointFit:
    """Result of :func:`fit_jointly`.

    Attributes:
        identity: (D,) fitted identity code, detached.
        expressions: (P, d_ex) fitted expression codes, one per posed scan, detached.
        losses: mean data term over the scans (NPHM units) at the codes before each step.
        seconds: wall time of the fit.
    """

    identity: torch.Tensor
    expressions: torch.Tensor
    losses: list[float]
    seconds: float
    pose: Similarity | None = None
    """With ``refine_pose``: the fitted correction of every scan, canonical -> canonical."""


def fit_jointly(
    identity: IdentityNetwork,
    expression: ExpressionNetwork,
    neutral: torch.Tensor | None,
    posed: list[torch.Tensor],
    initial_identity: torch.Tensor,
    initial_expression: torch.Tensor,
    params: EvaluateFitParams,
    seed: int = 0,
    refine_pose: bool = False,
) -> JointFit:
    """Identity and expression codes of one person fitted to all of their scans at once.

    Args:
        identity: trained identity network; fixed.
        expression: trained expression network; fixed.
        neutral: (N0, 3) points of the neutral scan, or None (posed scans only).
        posed: (N_p, 3) points of each posed scan; canonical frame, NPHM units, all on
            the networks' device and dtype.
        initial_identity: (D,) start of the identity code.
        initial_expression: (d_ex,) start of every expression code.
        params: steps (``identity_steps``), learning rate and its halvings, regularisers,
            Newton iterations and points per step and scan.
        seed: seed of the point subsets (scan i draws from seed + i).
        refine_pose: fit one similarity correction of all scans' points with the codes
            (about the first scan's centroid; see the module docstring).

    Returns:
        The codes (and pose), the mean data term per step and the wall time.

    Raises:
        ValueError: no scan, wrong shapes, non-finite inputs; "fit diverged: ..." as the
            single fits.
    """
    scans = ([] if neutral is None else [neutral]) + list(posed)
    if not scans:
        raise ValueError("fit_jointly needs at least one scan")
    for points in scans:
        _check_points(points)
    _check_code(initial_identity, identity.code_dim, "initial_identity")
    expression_dim = expression.config.expression_dim
    _check_code(initial_expression, expression_dim, "initial_expression")
    observed = [points.detach() for points in scans]
    subsets = [_point_subsets(len(points), params.batch_points, seed + i, points.device) for i, points in enumerate(observed)]
    first_posed = 0 if neutral is None else 1
    identity_dim = identity.code_dim
    codes_dim = identity_dim + len(posed) * expression_dim
    pose = _PoseCorrection(observed[0].mean(dim=0), codes_dim) if refine_pose else None
    with torch.no_grad():
        features = identity.identity_features(initial_identity.detach()[None])
        roots = [
            points - expression(points[None], initial_expression.detach()[None], features)[0]
            for points in observed[first_posed:]
        ]

    def loss(packed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        identity_code = packed[:identity_dim][None]
        expression_codes = packed[identity_dim:codes_dim].view(len(posed), expression_dim)
        if not bool(torch.isfinite(identity.anchor_positions(identity_code)).all()):
            raise FloatingPointError("anchor positions are non-finite")
        identity_features = identity.identity_features(identity_code)
        data = []
        for index, points in enumerate(observed):
            rows = next(subsets[index])
            chosen = points[rows] if pose is None else pose.apply(packed, points[rows])
            if index < first_posed:
                data.append(identity(chosen[None], identity_code).abs().mean())
                continue
            scan = index - first_posed
            term, roots[scan][rows] = _posed_data_term(
                identity, identity_code, expression, chosen, expression_codes[scan][None], identity_features,
                roots[scan][rows], params,
            )  # fmt: skip
            data.append(term)
        mean_data = torch.stack(data).mean()
        if pose is not None:
            mean_data = mean_data / pose.scale(packed)
        regulariser = identity_regulariser(identity, identity_code, params)[0]
        regulariser = regulariser + params.expression_regularisation * expression_codes.square().sum()
        return mean_data + regulariser, mean_data

    initial = torch.cat([initial_identity.detach(), initial_expression.detach().repeat(len(posed))])
    initial = initial if pose is None else pose.extend(initial)
    packed, losses, seconds = _minimise(loss, initial, params.identity_steps, params, "joint")
    return JointFit(
        packed[:identity_dim], packed[identity_dim:codes_dim].view(len(posed), expression_dim), losses, seconds,
        None if pose is None else pose.similarity(packed),
    )


def _posed_data_term(
    identity: IdentityNetwork,
    identity_codes: torch.Tensor,
    expression: ExpressionNetwork,
    posed: torch.Tensor,
    expression_codes: torch.Tensor,
    identity_features: torch.Tensor,
    roots: torch.Tensor,
    params: EvaluateFitParams,
) -> tuple[torch.Tensor, torch.Tensor]:
    """mean |SDF_id(x_c)| of posed points pulled back to the canonical space, and the roots.

    Args:
        identity, identity_codes: the identity network and (1, D) code (with or without grad).
        expression, expression_codes: the deformation and its (1, d_ex) code.
        posed: (n, 3) observed points; roots: (n, 3) their previous roots (the Newton start).
        identity_features: (1, F) the identity's features for the deformation.
        params: Newton iterations.

    Returns:
        (the data term, a scalar with the codes' gradients; the new (n, 3) roots, detached).
    """
    found = invert_deformation(
        expression, posed[None], expression_codes, identity_features, iterations=params.root_iterations, initial=roots[None]
    )
    # As in fit_identity: a NaN point would get SDF 0 on the sparse path, not NaN.
    if not bool(torch.isfinite(found).all()):
        raise FloatingPointError("canonical correspondences are non-finite")
    canonical = canonical_points_with_gradient(expression, found, posed[None], expression_codes, identity_features)
    return identity(canonical, identity_codes).abs().mean(), found[0]


@dataclasses.dataclass(frozen=True)
class _PoseCorrection:
    """The pose correction x' = e^sigma R(omega) (x - c) + c + tau, its 7 parameters
    [sigma, omega (a rotation vector), tau (NPHM units)] packed after the codes."""

    centre: torch.Tensor
    """(3,) c, the observed points' centroid."""
    offset: int
    """Where the pose starts in the packed variables."""

    def extend(self, codes: torch.Tensor) -> torch.Tensor:
        """The packed start: the codes, then the identity correction (zeros)."""
        return torch.cat([codes.detach(), codes.new_zeros(7)])

    def scale(self, packed: torch.Tensor) -> torch.Tensor:
        return packed[self.offset].exp()

    def apply(self, packed: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """(n, 3) points corrected, differentiable in ``packed``."""
        pose = packed[self.offset : self.offset + 7]
        # The exponential of the skew matrix: smooth at omega = 0, where Rodrigues' formula divides by |omega|.
        zero = pose.new_zeros(())
        x, y, z = pose[1], pose[2], pose[3]
        skew = torch.stack([torch.stack([zero, -z, y]), torch.stack([z, zero, -x]), torch.stack([-y, x, zero])])
        rotation = torch.linalg.matrix_exp(skew)
        return pose[0].exp() * (points - self.centre) @ rotation.T + self.centre + pose[4:7]

    def similarity(self, packed: torch.Tensor) -> Similarity:
        """The fitted correction as a similarity (canonical frame -> canonical frame)."""
        with torch.no_grad():
            origin = self.apply(packed, self.centre.new_zeros(1, 3))[0]
            rotation = (self.apply(packed, torch.eye(3, dtype=self.centre.dtype)) - origin) / self.scale(packed)
        return Similarity(float(self.scale(packed)), rotation.T.double().numpy(), origin.double().numpy())


DataTerm = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""An expression fit's data term: (rows of this step's points, (1, d_ex) code) -> scalar."""


def _fit_expression_code(
    identity: IdentityNetwork,
    identity_code: torch.Tensor,
    deformation: ExpressionNetwork,
    points: torch.Tensor,
    initial_code: torch.Tensor,
    params: EvaluateFitParams,
    seed: int,
    data_term: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], DataTerm],
    what: str,
) -> ExpressionFit:
    """The expression fit both directions share: the inputs checked, Adam on the code of
    ``data_term(observed, identity_codes, identity_features)``'s term plus
    lambda_ex ||z_ex||^2 (arguments as :func:`fit_expression`).

    Raises:
        ValueError: wrong shapes or non-finite points, codes or anchor positions; a
            diverged fit.
    """
    _check_points(points)
    _check_code(identity_code, identity.code_dim, "identity_code")
    _check_code(initial_code, deformation.config.expression_dim, "initial_code")
    observed = points.detach()
    subsets = _point_subsets(len(observed), params.batch_points, seed, observed.device)
    identity_codes = identity_code.detach()[None]
    with torch.no_grad():
        identity_features = identity.identity_features(identity_codes)
    if not bool(torch.isfinite(identity_features).all()):
        raise ValueError("identity_code gives non-finite anchor positions")
    term = data_term(observed, identity_codes, identity_features)

    def loss(code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        data = term(next(subsets), code[None])
        return data + params.expression_regularisation * code.square().sum(), data

    code, losses, seconds = _minimise(loss, initial_code, params.expression_steps, params, what)
    return ExpressionFit(code=code, losses=losses, seconds=seconds)


def _point_subsets(count: int, batch_points: int, seed: int, device: torch.device) -> Iterator[torch.Tensor]:
    """Row indices of each step's points: all of them, or a fresh random subset of
    ``batch_points`` (without replacement), reproducible from ``seed``."""
    if batch_points == 0 or batch_points >= count:
        every = torch.arange(count, device=device)
        while True:
            yield every
    generator = torch.Generator().manual_seed(seed)
    while True:
        yield torch.randperm(count, generator=generator)[:batch_points].to(device)


def _check_points(points: torch.Tensor) -> None:
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise ValueError(f"points must be (N, 3) with N >= 1, got {tuple(points.shape)}")
    bad = ~torch.isfinite(points).all(dim=1)
    if bool(bad.any()):
        first = int(torch.nonzero(bad)[0, 0])
        raise ValueError(f"points: {int(bad.sum())} of {len(points)} are non-finite (first at row {first})")


def _check_code(code: torch.Tensor, length: int, name: str) -> None:
    if code.shape != (length,):
        raise ValueError(f"{name} must be ({length},), got {tuple(code.shape)}")
    if not bool(torch.isfinite(code).all()):
        raise ValueError(f"{name} is non-finite")


def _minimise(
    loss: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
    initial_code: torch.Tensor,
    steps: int,
    params: EvaluateFitParams,
    what: str,
) -> tuple[torch.Tensor, list[float], float]:
    """Adam on one code with the halving schedule; stops on a non-finite loss.

    Args:
        loss: code (D,) (or several codes and a pose, packed) -> (total loss, data
            term), both scalars; raises ``FloatingPointError`` when an intermediate is
            non-finite.
        initial_code: (D,) start.
        steps: Adam steps.
        params: learning rate and halving fractions.
        what: "identity" or "expression", for messages.

    Returns:
        (fitted code (D,) detached, data term before each step, wall seconds).
    """
    start = time.perf_counter()
    code = initial_code.detach().clone().requires_grad_(True)
    optimiser = torch.optim.Adam([code], lr=params.learning_rate)
    halving_steps = [int(fraction * steps) for fraction in params.halve_at]
    losses: list[float] = []
    for step in range(steps):
        learning_rate = params.learning_rate * 0.5 ** sum(step >= halving for halving in halving_steps)
        for group in optimiser.param_groups:
            group["lr"] = learning_rate
        with torch.enable_grad():
            try:
                total, data = loss(code)
                total_value, data_value = float(total.detach()), float(data.detach())
                if not math.isfinite(total_value):
                    raise FloatingPointError(f"loss is {total_value} (data term {data_value})")
            except FloatingPointError as error:
                raise ValueError(
                    f"fit diverged: {what} fit, step {step + 1} of {steps} (learning rate {learning_rate:.3g}): {error}"
                ) from None
            # Gradient of the code only: the networks' parameters get no .grad.
            (code.grad,) = torch.autograd.grad(total, [code])
        optimiser.step()
        losses.append(data_value)
    seconds = time.perf_counter() - start
    if losses:
        logger.info(
            "%s fit: %d steps in %.2f s, data term %.4g -> %.4g (NPHM units)",
            what, steps, seconds, losses[0], losses[-1],
        )
    return code.detach(), losses, seconds
