"""The NPHM identity network: local SDF members on facial anchors blended with a global one.

Paper sec. 4.1. The signed distance of a subject's neutral head at a point x of the
canonical frame (NPHM units, x = 0 the symmetry plane) is a blend of K + 1 member SDFs:

    sdf(x) = sum_k w_k(x) f_k(x),    w = softmax(l),
    l_k = -||x - a_k||^2 / blend_scale (local anchors),  l_global = -global_distance_sq / blend_scale

Local member k runs MLP_member[k] on [p_k, z_glob, z_k] with p_k = x - a_k, x-negated when
the anchor is the mirrored one of a symmetric pair (both anchors of a pair share one MLP);
the global member runs its own MLP on [x, z_glob, z_0]. Anchors a_k = mean anchor +
MLP_pos(z_glob). A subject's code is [z_glob, z_1..z_K, z_0].

Two evaluation paths use the same parameters:

- ``dense``: every member on every point with batched matrix products over the member
  axis (the reference implementation's way), cost ~ (K + 1) N.
- ``sparse`` (default): per point, only the members whose blend weight w_k is at least
  ``sparse_threshold``, kept weights renormalised to sum to one. Pairs (point, member)
  are sorted by member MLP once and each MLP runs on its rows in one matrix product per
  layer. With delta the dropped weight mass at a point (delta < K * sparse_threshold):

      |sparse - dense| <= 2 delta max_k |f_k|,

  since sparse - dense = (1/(1 - delta) - 1) sum_kept w_k f_k - sum_dropped w_k f_k and
  each term is at most delta max_k |f_k|. The renormalised kept weights are at
  total-variation distance delta from w, so with grad w_k = w_k (g_k - sum_j w_j g_j),
  g_k = grad l_k = -2 (x - a_k) / blend_scale (g = 0 for the global member),

      |grad sparse - grad dense| <= 2 delta (max_k |grad f_k| + 3 max_k |f_k| max_k |g_k|).

  Dropped members have weights far below the threshold, so measured deviations are far
  below these bounds. The default threshold 1e-5 was chosen on the benchmark
  (``bench/identity_network.py``, paper size, codes ~ N(0, 0.1)): max |sparse - dense|
  1e-5 units (0.0025 mm) and gradient difference 5e-4 with 7.3 of 40 members per point;
  1e-4 gives 9e-5 units and 6e-3 with 5.9 members, too close to a 1e-4-unit tolerance.

Training needs the SDF's spatial gradient too (eikonal and normal terms).
``sdf_and_gradient`` gives the sparse path's value and gradient explicitly, each member's
by :mod:`~nphm_core.models.softplus_mlp` and the blend's in closed form, so the loss
is differentiated by one first-order backward instead of autograd's double backward of
``forward`` (the same arithmetic; ``bench/identity_network.py`` times both).

Both paths project the codes through the code columns of the first and the skip layer once
per (subject, anchor) instead of concatenating the codes to every point: the same
arithmetic, done once per anchor rather than once per point. The sparse path adds those
projections to a member's rows by one matrix product of [p, one-hot (slot, subject)]
with [position columns; projections] (a few columns more than p alone) rather than by
gathering a (pairs, hidden) copy of them: the gather and the copy it forces into each
product cost about a quarter of an evaluation.
"""
from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import torch
import torch.nn.functional as F

from nphm_core.models.anchors import AnchorLayout
from nphm_core.models.config import IdentityModelParams
from nphm_core.models.softplus_mlp import softplus_mlp_with_input_gradient

logger = logging.getLogger(__name__)

_SKIP_SCALE = 1.0 / math.sqrt(2.0)
"""Scale of the skip layer's concatenated input (IGR, the reference): keeps the activation
norm of the geometric initialisation across the concatenation."""

_REFIT_SHELLS = (0.8, 1.0, 1.2)
"""Radii, relative to init_radius, of the shells the output layer is refit on at init."""
_REFIT_RIDGE = 1e-3
"""Ridge weight of that refit relative to the mean squared feature, towards the SAL values."""


class IdentityNetwork(torch.nn.Module):
    """Identity SDF of NPHM (sec. 4.1): K local members on anchors plus one global member.

    Member MLP parameters are stacked per layer over the M = layout.members + 1 member MLPs
    (the global member last): ``weights[i]`` (M, in_i, out_i), ``biases[i]`` (M, out_i).
    Layer 0 takes [p (3), z_glob (G), z_k (L)]; layer ``skip_layer`` takes
    [activations (hidden), p, z_glob, z_k] scaled by 1/sqrt(2); the last maps hidden -> 1.

    "Slots" index the K + 1 blend members: slot k < K is anchor k, slot K the global member.

    Args:
        config: the ``nphm.identity`` (or ``npm.identity``) section: sizes and constants
            (its anchor count and symmetry are ``layout``'s).
        layout: anchors and their member MLPs; ``layout.count == 0`` is NPM (global
            member alone, no MLP_pos).
        mean_anchor_positions: (K, 3) mean anchor positions over the training subjects,
            canonical frame, NPHM units; MLP_pos predicts offsets from them.
    """

    def __init__(
        self, config: IdentityModelParams, layout: AnchorLayout, mean_anchor_positions: np.ndarray | torch.Tensor
    ):
        super().__init__()
        anchor_count = layout.count
        mean = torch.as_tensor(np.asarray(mean_anchor_positions, dtype=np.float32))
        if mean.shape != (anchor_count, 3):
            raise ValueError(f"mean_anchor_positions: expected ({anchor_count}, 3), got {tuple(mean.shape)}")
        if not 1 <= config.skip_layer < config.layers:
            raise ValueError(f"skip_layer must be in [1, layers), got {config.skip_layer} with {config.layers} layers")
        if not 0.0 <= config.sparse_threshold < 0.5 / (anchor_count + 1):
            limit = 0.5 / (anchor_count + 1)
            raise ValueError(f"sparse_threshold must be in [0, {limit:.3g}) for {anchor_count} anchors")
        if config.init_centre[0] != 0.0:
            raise ValueError("init_centre must lie on the symmetry plane x = 0")
        self.config = config
        self.layout = layout
        self.anchor_count = anchor_count
        self.member_count = layout.members + 1
        slot_member = np.concatenate([layout.member, [layout.members]]).astype(np.int64)
        slot_sign = np.ones((anchor_count + 1, 3), dtype=np.float32)
        slot_sign[:anchor_count][layout.mirrored, 0] = -1.0
        self.register_buffer("mean_anchor_positions", mean)
        self.register_buffer("slot_member", torch.from_numpy(slot_member))
        self.register_buffer("slot_sign", torch.from_numpy(slot_sign))
        # Slots ordered by member MLP, so the sparse path enumerates pairs grouped by MLP.
        slot_order = np.argsort(slot_member, kind="stable")
        self.register_buffer("slot_order", torch.from_numpy(slot_order))
        # Each member's slots (its anchor, both anchors of a shared pair), padded with -1,
        # and each slot's rank among its member's slots: a pair's one-hot column.
        self.member_slot_count = int(np.bincount(slot_member).max())
        member_slots = np.full((self.member_count, self.member_slot_count), -1, dtype=np.int64)
        slot_rank = np.zeros(anchor_count + 1, dtype=np.int64)
        for slot in slot_order:
            rank = int((member_slots[slot_member[slot]] >= 0).sum())
            member_slots[slot_member[slot], rank] = slot
            slot_rank[slot] = rank
        # Derived from the layout, so not in the state dict: checkpoints stay loadable.
        self.register_buffer("member_slots", torch.from_numpy(member_slots), persistent=False)
        self.register_buffer("slot_rank", torch.from_numpy(slot_rank), persistent=False)

        input_dim = 3 + config.global_dim + config.local_dim
        hidden_inputs = [config.hidden] * (config.layers - 1)
        hidden_inputs[config.skip_layer - 1] += input_dim  # [activations, member input]
        in_widths = [input_dim, *hidden_inputs, config.hidden]
        out_widths = [config.hidden] * config.layers + [1]
        self.weights = torch.nn.ParameterList(
            torch.nn.Parameter(torch.empty(self.member_count, i, o)) for i, o in zip(in_widths, out_widths)
        )
        self.biases = torch.nn.ParameterList(torch.nn.Parameter(torch.empty(self.member_count, o)) for o in out_widths)
        if anchor_count:
            self.position_mlp = torch.nn.Sequential(
                torch.nn.Linear(config.global_dim, config.pos_hidden),
                torch.nn.ReLU(),
                torch.nn.Linear(config.pos_hidden, config.pos_hidden),
                torch.nn.ReLU(),
                torch.nn.Linear(config.pos_hidden, 3 * anchor_count),
            )
            # Zero last layer: the initial anchors are the mean anchors.
            torch.nn.init.zeros_(self.position_mlp[-1].weight)
            torch.nn.init.zeros_(self.position_mlp[-1].bias)
        else:
            self.position_mlp = None
        self._geometric_init()
        logger.info(
            "identity network: %d anchors, %d member MLPs, code_dim %d, %d parameters",
            anchor_count, self.member_count, self.code_dim, sum(p.numel() for p in self.parameters()),
        )

    @property
    def code_dim(self) -> int:
        """D = global_dim + (K + 1) * local_dim."""
        return self.config.global_dim + (self.anchor_count + 1) * self.config.local_dim

    def _geometric_init(self) -> None:
        """SAL/IGR geometric init, then a ridge refit of the output layer to the sphere.

        Hidden layers N(0, 2 / out), zero bias; output layer weights sqrt(pi / hidden),
        bias -r: with ReLU-like activations this approximates ||q|| - r of the layer-0
        position input q. A member sees p = S_k (x - a_k) (S_k the x-flip of mirrored
        anchors, identity otherwise), so the position columns' biases of layer 0 and the
        skip layer fold in o_m = S_k a_k - c (averaged over the member's anchors): then
        q = p + o_m = S_k (x - c) because S_k c = c, and ||q|| = ||x - c|| for both anchors
        of a pair whose mean positions are mirror images. The global member sees x: o = -c.

        At width 200 that init is only a rough sphere: Softplus(beta=100) adds a positive
        offset to activations of a few hundredths, and the gain of random layers varies
        by member, so a member is off by up to ~0.15 units (measured). Each member's output
        layer is therefore refit by ridge least squares (pulled towards the SAL values) to
        ||q|| - r at zero codes on shells at 0.8, 1 and 1.2 r: it then matches the sphere
        to ~0.02 units within 0.15 units of it, gradient norms 0.75-1.15.
        """
        config = self.config
        centre = torch.tensor(config.init_centre, dtype=torch.float32)
        offsets = torch.zeros(self.member_count, 3)
        counts = torch.zeros(self.member_count, 1)
        oriented_mean = self.mean_anchor_positions * self.slot_sign[: self.anchor_count]
        offsets.index_add_(0, self.slot_member[: self.anchor_count], oriented_mean)
        counts.index_add_(0, self.slot_member[: self.anchor_count], torch.ones(self.anchor_count, 1))
        offsets = offsets / counts.clamp(min=1.0) - centre
        skip = config.skip_layer
        with torch.no_grad():
            for weight, bias in zip(self.weights[:-1], self.biases[:-1]):
                weight.normal_(0.0, math.sqrt(2.0) / math.sqrt(weight.shape[-1]))
                bias.zero_()
            self.weights[-1].normal_(math.sqrt(math.pi) / math.sqrt(config.hidden), 1e-5)
            self.biases[-1].fill_(-config.init_radius)
            self.biases[0].copy_(torch.einsum("mc,mch->mh", offsets, self.weights[0][:, :3]))
            skip_position = self.weights[skip][:, config.hidden : config.hidden + 3]
            self.biases[skip].copy_(_SKIP_SCALE * torch.einsum("mc,mch->mh", offsets, skip_position))
            self._refit_output_layer(offsets)

    def _refit_output_layer(self, offsets: torch.Tensor) -> None:
        """Ridge least squares of each member's output layer to the init sphere (see ``_geometric_init``).

        Args:
            offsets: (M, 3) o_m, member input p = q - o_m for q relative to the sphere centre.
        """
        config = self.config
        shells = [_fibonacci_sphere(512) * config.init_radius * scale for scale in _REFIT_SHELLS]
        relative = torch.from_numpy(np.concatenate(shells)).float()
        target = (relative.norm(dim=1) - config.init_radius).double()
        for member in range(self.member_count):
            weights = [weight[member] for weight in self.weights]
            biases = [bias[member] for bias in self.biases]
            # Zero codes: the code projections are the layer biases.
            position = relative - offsets[member]
            first = torch.addmm(biases[0], position, weights[0][:3])
            skip_position = weights[config.skip_layer][config.hidden : config.hidden + 3]
            skip = torch.addmm(biases[config.skip_layer], position, skip_position, alpha=_SKIP_SCALE)
            features = self._member_features(weights, biases, first, skip).double()
            design = torch.cat([features, features.new_ones(len(features), 1)], dim=1)
            initial = torch.cat([weights[-1][:, 0], biases[-1]]).double()
            normal = design.T @ design
            regulariser = _REFIT_RIDGE * normal.diagonal().mean() * torch.eye(len(normal), dtype=normal.dtype)
            update = torch.linalg.solve(normal + regulariser, design.T @ (target - design @ initial))
            fitted = (initial + update).to(weights[-1].dtype)
            weights[-1].copy_(fitted[:-1, None])
            biases[-1].copy_(fitted[-1:])

    def split_code(self, codes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Split (B, D) codes into z_glob (B, G), z_local (B, K, L) and z_0 (B, L) (views)."""
        self._check_codes(codes)
        glob, local = self.config.global_dim, self.config.local_dim
        batch = codes.shape[0]
        end_local = glob + self.anchor_count * local
        return codes[:, :glob], codes[:, glob:end_local].view(batch, self.anchor_count, local), codes[:, end_local:]

    def anchor_positions(self, codes: torch.Tensor) -> torch.Tensor:
        """(B, D) codes -> (B, K, 3) anchor positions, canonical frame, NPHM units."""
        self._check_codes(codes)
        batch = codes.shape[0]
        if self.position_mlp is None:
            return codes.new_zeros(batch, 0, 3)
        offsets = self.position_mlp(codes[:, : self.config.global_dim]).view(batch, self.anchor_count, 3)
        return self.mean_anchor_positions + offsets

    def blend_weights(self, points: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """Blend weights of the K + 1 members.

        Args:
            points: (B, N, 3) canonical frame, NPHM units.
            anchors: (B, K, 3) anchor positions, same frame.

        Returns:
            (B, N, K + 1) weights, the global member last; rows sum to one.
        """
        return self._log_weights(points, anchors).softmax(dim=-1)

    def forward(self, points: torch.Tensor, codes: torch.Tensor, dense: bool = False) -> torch.Tensor:
        """Signed distance of each subject's neutral head.

        Args:
            points: (B, N, 3) float, canonical frame, NPHM units.
            codes: (B, D) identity codes [z_glob, z_1..z_K, z_0], same dtype.
            dense: evaluate every member everywhere (reference path) instead of the sparse
                path; both agree within the bound in the module docstring.

        Returns:
            (B, N) signed distances, NPHM units (negative inside).
        """
        slot_anchors, log_weights, first_latent, skip_latent = self._blend_inputs(points, codes)
        if dense:
            return self._dense_sdf(points, slot_anchors, log_weights.softmax(dim=-1), first_latent, skip_latent)
        return self._sparse_sdf(points, slot_anchors, log_weights, first_latent, skip_latent)

    def sdf_and_gradient(self, points: torch.Tensor, codes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sparse-path signed distance and its spatial gradient, without a double backward.

        The same values as ``forward`` and autograd's gradient of it (to float rounding),
        but the gradient is computed explicitly (``softplus_mlp_with_input_gradient`` per
        member, the blend's derivative in closed form), so a loss on it is differentiated
        by one first-order backward.

        Args:
            points: (B, N, 3) float, canonical frame, NPHM units.
            codes: (B, D) identity codes, same dtype.

        Returns:
            sdf (B, N), NPHM units, and d sdf / d x (B, N, 3), both differentiable once
            with respect to the weights, the codes and the points.
        """
        return self._sparse_sdf_and_gradient(points, *self._blend_inputs(points, codes))

    def active_members(self, points: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """(B, N) int64: members the sparse path evaluates at each point (1..K + 1)."""
        self._check_points(points, codes)
        with torch.no_grad():
            keep, _ = self._select_members(self._log_weights(points, self.anchor_positions(codes)))
        return keep.sum(dim=-1)

    def identity_features(self, codes: torch.Tensor) -> torch.Tensor:
        """(B, D) codes -> (B, G + K L + 3 K) [z_glob, z_1..z_K, a_1..a_K] for the expression network."""
        anchors = self.anchor_positions(codes)
        code_end = self.config.global_dim + self.anchor_count * self.config.local_dim
        return torch.cat([codes[:, :code_end], anchors.flatten(1)], dim=1)

    def symmetry_pairs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mirror-partner anchors (first, second), each (P,) int64, first < second.

        From ``layout.partner``, whether or not the layout shares weights: the symmetry
        loss pulls z_first and z_second together.
        """
        partner = torch.as_tensor(self.layout.partner, dtype=torch.int64)
        first = torch.nonzero(partner > torch.arange(len(partner)), as_tuple=True)[0]
        return first.to(self.slot_member.device), partner[first].to(self.slot_member.device)

    # -- internals -------------------------------------------------------------------------

    def _check_codes(self, codes: torch.Tensor) -> None:
        if codes.ndim != 2 or codes.shape[1] != self.code_dim:
            raise ValueError(f"codes: expected (B, {self.code_dim}), got {tuple(codes.shape)}")

    def _check_points(self, points: torch.Tensor, codes: torch.Tensor) -> None:
        self._check_codes(codes)
        if points.ndim != 3 or points.shape[2] != 3 or points.shape[0] != codes.shape[0]:
            raise ValueError(f"points: expected ({codes.shape[0]}, N, 3), got {tuple(points.shape)}")
        # The sparse path drops members with NaN weights, which would turn NaN into 0.
        if not (torch.isfinite(points).all() and torch.isfinite(codes).all()):
            raise ValueError("points or codes hold non-finite values")

    def _blend_inputs(self, points: torch.Tensor, codes: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """What both paths start from: (B, K + 1, 3) slot anchors (the global member's at
        the origin), (B, N, K + 1) log blend weights and the code projections."""
        self._check_points(points, codes)
        anchors = self.anchor_positions(codes)
        log_weights = self._log_weights(points, anchors)
        slot_anchors = torch.cat([anchors, anchors.new_zeros(anchors.shape[0], 1, 3)], dim=1)
        return slot_anchors, log_weights, *self._latent_projections(codes)

    def _log_weights(self, points: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """(B, N, K + 1) log blend weights, global member last."""
        config = self.config
        squared = (points[:, :, None, :] - anchors[:, None, :, :]).square().sum(dim=-1)
        global_column = points.new_full((*points.shape[:2], 1), -config.global_distance_sq / config.blend_scale)
        return torch.cat([-squared / config.blend_scale, global_column], dim=-1)

    def _latent_projections(self, codes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Code columns of layer 0 and of the skip layer applied per (subject, slot), biases included.

        Returns:
            (B, K + 1, hidden) each; the skip one carries the 1/sqrt(2) input scale.
        """
        config = self.config
        batch = codes.shape[0]
        glob = codes[:, : config.global_dim]
        member_codes = codes[:, config.global_dim :].view(batch, self.anchor_count + 1, config.local_dim)
        projections = []
        for layer, scale, code_start in ((0, 1.0, 3), (config.skip_layer, _SKIP_SCALE, config.hidden + 3)):
            weight = self.weights[layer][self.slot_member]  # (K + 1, in, hidden)
            glob_columns = weight[:, code_start : code_start + config.global_dim]
            local_columns = weight[:, code_start + config.global_dim :]
            projected = torch.einsum("bg,sgh->bsh", glob, glob_columns)
            projected = projected + torch.einsum("bsl,slh->bsh", member_codes, local_columns)
            projections.append(scale * projected + self.biases[layer][self.slot_member])
        return projections[0], projections[1]

    def _select_members(self, log_weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Members kept by the sparse path and their renormalised weights, both (B, N, K + 1)."""
        weights = log_weights.softmax(dim=-1)
        keep = weights >= self.config.sparse_threshold
        kept = torch.where(keep, weights, torch.zeros_like(weights))
        return keep, kept / kept.sum(dim=-1, keepdim=True)

    def _dense_sdf(self, points, slot_anchors, weights, first_latent, skip_latent) -> torch.Tensor:
        """Every member on every point: (K + 1) batched products per layer, weights gathered per slot.

        Args:
            points: (B, N, 3); slot_anchors: (B, K + 1, 3), the global member's at the origin;
            weights: (B, N, K + 1) blend weights; first_latent, skip_latent: (B, K + 1, hidden).

        Returns:
            (B, N) sdf.
        """
        config = self.config
        batch, count = points.shape[:2]
        slots = self.anchor_count + 1
        member = self.slot_member
        local = (points[:, None] - slot_anchors[:, :, None]) * self.slot_sign[None, :, None]  # (B, S, N, 3)
        local = local.transpose(0, 1).reshape(slots, batch * count, 3)

        def add_latent(product: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
            # product (S, B N, H) + latent (B, S, H) broadcast over the points of each subject
            summed = product.view(slots, batch, count, -1) + latent.transpose(0, 1)[:, :, None]
            return summed.view(slots, batch * count, -1)

        skip_position = slice(config.hidden, config.hidden + 3)
        hidden = self._activation(add_latent(torch.bmm(local, self.weights[0][:, :3][member]), first_latent))
        for layer in range(1, config.layers):
            weight = self.weights[layer][member]
            if layer == config.skip_layer:
                product = torch.bmm(hidden, weight[:, : config.hidden]) + torch.bmm(local, weight[:, skip_position])
                hidden = self._activation(add_latent(_SKIP_SCALE * product, skip_latent))
            else:
                hidden = self._activation(torch.baddbmm(self.biases[layer][member][:, None], hidden, weight))
        member_sdf = torch.baddbmm(self.biases[-1][member][:, None], hidden, self.weights[-1][member])
        member_sdf = member_sdf.view(slots, batch, count).permute(1, 2, 0)
        return (weights * member_sdf).sum(dim=-1)

    def _sparse_pairs(self, points, slot_anchors, log_weights, first_latent, skip_latent) -> _SparsePairs:
        """The sparse path's (point, slot) pairs, grouped by member MLP, and their inputs.

        Args as ``_dense_sdf``, with (B, N, K + 1) log blend weights instead of weights.
        """
        batch, count = points.shape[:2]
        slots = self.anchor_count + 1
        keep, kept_weights = self._select_members(log_weights)
        # Pairs grouped by member MLP: slots in member order, then subject, then point.
        order_position, pair_subject, pair_point = torch.nonzero(keep.permute(2, 0, 1)[self.slot_order], as_tuple=True)
        pair_slot = self.slot_order[order_position]
        rows_per_member = torch.bincount(self.slot_member[pair_slot], minlength=self.member_count).tolist()
        flat_point = pair_subject * count + pair_point
        pair_anchors = slot_anchors.reshape(-1, 3).index_select(0, pair_subject * slots + pair_slot)
        pair_sign = self.slot_sign.index_select(0, pair_slot)
        local = (points.reshape(-1, 3).index_select(0, flat_point) - pair_anchors) * pair_sign
        pair_weights = kept_weights.reshape(-1).index_select(0, flat_point * slots + pair_slot)
        # [p, one-hot of (slot rank, subject)]: times [position columns; code projections]
        # it gives p W + projection of the pair's slot and subject.
        columns = self.member_slot_count * batch
        one_hot = F.one_hot(self.slot_rank[pair_slot] * batch + pair_subject, columns).to(local.dtype)
        design = torch.cat([local, one_hot], dim=1)
        first_stack, skip_stack = self._member_stacks(first_latent, skip_latent)
        return _SparsePairs(
            rows_per_member, flat_point, pair_slot, pair_sign, local, pair_weights,
            design.split(rows_per_member), first_stack.unbind(0), skip_stack.unbind(0),
        )

    def _sparse_sdf(self, points, slot_anchors, log_weights, first_latent, skip_latent) -> torch.Tensor:
        """Each member MLP on its (point, slot) pairs only; results scatter-added per point.

        Args as ``_dense_sdf``, with (B, N, K + 1) log blend weights instead of weights.
        """
        batch, count = points.shape[:2]
        pairs = self._sparse_pairs(points, slot_anchors, log_weights, first_latent, skip_latent)
        weights, biases = self._per_member_parameters()
        member_sdf = []
        for member, rows in enumerate(pairs.rows_per_member):
            if rows == 0:
                continue
            design = pairs.design[member]
            features = self._member_features(
                [weight[member] for weight in weights], [bias[member] for bias in biases],
                design @ pairs.first_stacks[member], design @ pairs.skip_stacks[member],
            )
            member_sdf.append(torch.addmm(biases[-1][member], features, weights[-1][member]))
        weighted = torch.cat(member_sdf).squeeze(1) * pairs.weights
        return points.new_zeros(batch * count).index_add(0, pairs.flat_point, weighted).view(batch, count)

    def _sparse_sdf_and_gradient(
        self, points, slot_anchors, log_weights, first_latent, skip_latent
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The sparse path's sdf and its spatial gradient, both differentiable once.

        Per pair the member's value f and input gradient come from
        ``softplus_mlp_with_input_gradient``; the blend's gradient is explicit: with the
        kept weights w_k = exp(l_k) / sum_kept exp(l_j) and g_k = grad l_k,

            grad sdf = sum_k w_k (grad f_k + f_k g_k) - sdf sum_k w_k g_k.

        Args as ``_sparse_sdf``. Returns (B, N) sdf and (B, N, 3) gradient.
        """
        config = self.config
        batch, count = points.shape[:2]
        pairs = self._sparse_pairs(points, slot_anchors, log_weights, first_latent, skip_latent)
        skip = config.skip_layer
        weights, biases = self._per_member_parameters()
        member_sdf, member_gradient = [], []
        for member, rows in enumerate(pairs.rows_per_member):
            if rows == 0:
                continue
            design = pairs.design[member]
            first_stack, skip_stack = pairs.first_stacks[member], pairs.skip_stacks[member]
            hidden_weights = [weight[member] for weight in weights[1:-1]]
            hidden_weights[skip - 1] = _SKIP_SCALE * hidden_weights[skip - 1][: config.hidden]
            hidden_biases = [None if layer == skip else biases[layer][member] for layer in range(1, config.layers)]
            sdf, first_gradient, skip_gradient = softplus_mlp_with_input_gradient(
                design @ first_stack, design @ skip_stack, hidden_weights, hidden_biases,
                weights[-1][member], biases[-1][member], skip, config.softplus_beta,
            )
            member_sdf.append(sdf)
            # p enters through the first three design columns of both products.
            member_gradient.append(first_gradient @ first_stack[:3].T + skip_gradient @ skip_stack[:3].T)
        pair_sdf = torch.cat(member_sdf).squeeze(1)
        # p = S (x - a), so grad_x f = S grad_p f and x - a = S p.
        pair_gradient = torch.cat(member_gradient) * pairs.sign
        is_local = (pairs.slot < self.anchor_count).to(points.dtype)[:, None]
        log_weight_gradient = (-2.0 / config.blend_scale) * pairs.local * pairs.sign * is_local
        weighted = pairs.weights[:, None]
        sdf = points.new_zeros(batch * count).index_add(0, pairs.flat_point, pair_sdf * pairs.weights)
        blend_gradient = points.new_zeros(batch * count, 3).index_add(0, pairs.flat_point, weighted * log_weight_gradient)
        member_terms = weighted * (pair_gradient + pair_sdf[:, None] * log_weight_gradient)
        gradient = points.new_zeros(batch * count, 3).index_add(0, pairs.flat_point, member_terms)
        gradient = gradient - sdf[:, None] * blend_gradient
        return sdf.view(batch, count), gradient.view(batch, count, 3)

    def _per_member_parameters(self) -> tuple[list[tuple[torch.Tensor, ...]], list[tuple[torch.Tensor, ...]]]:
        """Per layer, each member MLP's weight and bias, as views of the stacked parameters.

        unbind instead of slicing and indexing per member: its backward is one
        concatenation, not one zero-filled full-size gradient per member.
        """
        return [weight.unbind(0) for weight in self.weights], [bias.unbind(0) for bias in self.biases]

    def _member_stacks(self, first_latent: torch.Tensor, skip_latent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Right-hand sides of the sparse path's design products, one per member MLP.

        Args:
            first_latent, skip_latent: (B, K + 1, hidden) code projections (``_latent_projections``).

        Returns:
            (M, 3 + S B, hidden) each, S = ``member_slot_count``: layer 0's position columns
            (the skip layer's, scaled by 1/sqrt(2)), then the projections of the member's
            slot of rank r for subject b in row 3 + r B + b (zero for a missing slot).
        """
        config = self.config
        present = (self.member_slots >= 0)[:, :, None, None]
        gather = self.member_slots.clamp(min=0)
        stacks = []
        positions = (self.weights[0][:, :3], _SKIP_SCALE * self.weights[config.skip_layer][:, config.hidden : config.hidden + 3])
        for position_columns, latent in zip(positions, (first_latent, skip_latent)):
            member_latent = latent.transpose(0, 1)[gather] * present  # (M, S, B, hidden)
            stacks.append(torch.cat([position_columns, member_latent.flatten(1, 2)], dim=1))
        return stacks[0], stacks[1]

    def _member_features(self, weights, biases, first, skip) -> torch.Tensor:
        """Last hidden layer of one member MLP on its rows.

        Args:
            weights, biases: that member's per-layer (in, out) weights and (out,) biases.
            first: (R, hidden) pre-activation of layer 0 (p W_p + code projection).
            skip: (R, hidden) the skip layer's pre-activation less its hidden columns'
                term: (p W_p) / sqrt(2) + code projection.

        Returns:
            (R, hidden) activations fed to the output layer.
        """
        config = self.config
        hidden = self._activation(first)
        for layer in range(1, config.layers):
            if layer == config.skip_layer:
                hidden_columns = weights[layer][: config.hidden]
                hidden = self._activation(torch.addmm(skip, hidden, hidden_columns, alpha=_SKIP_SCALE))
            else:
                hidden = self._activation(torch.addmm(biases[layer], hidden, weights[layer]))
        return hidden

    def _activation(self, values: torch.Tensor) -> torch.Tensor:
        return F.softplus(values, beta=self.config.softplus_beta)


@dataclasses.dataclass(frozen=True)
class _SparsePairs:
    """The sparse path's (point, slot) pairs, P in all, grouped by member MLP."""

    rows_per_member: list[int]
    """Pairs of each member MLP, in member order (the pairs' order)."""
    flat_point: torch.Tensor
    """(P,) int64 index b N + n of each pair's point."""
    slot: torch.Tensor
    """(P,) int64 blend slot (K: the global member)."""
    sign: torch.Tensor
    """(P, 3) the slot's x-flip S (1 or -1 per axis)."""
    local: torch.Tensor
    """(P, 3) member input p = S (x - a)."""
    weights: torch.Tensor
    """(P,) renormalised kept blend weights."""
    design: tuple[torch.Tensor, ...]
    """Per member, (rows, 3 + S B) [p, one-hot of (slot rank, subject)]."""
    first_stacks: tuple[torch.Tensor, ...]
    """Per member, (3 + S B, hidden) right-hand side of layer 0's product."""
    skip_stacks: tuple[torch.Tensor, ...]
    """Per member, the skip layer's (3 + S B, hidden) right-hand side."""


def _fibonacci_sphere(count: int) -> np.ndarray:
    """(count, 3) float64 near-uniform unit vectors (deterministic)."""
    index = np.arange(count) + 0.5
    polar = np.arccos(1.0 - 2.0 * index / count)
    azimuth = np.pi * (1.0 + math.sqrt(5.0)) * index
    return np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1)


def sdf_with_gradient(
    network: IdentityNetwork, points: torch.Tensor, codes: torch.Tensor, create_graph: bool = True, dense: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance and its spatial gradient (for the eikonal and normal terms).

    The identity network's sparse path gives both explicitly (``sdf_and_gradient``);
    the dense path and any other callable go through ``autograd_sdf_with_gradient``.

    Args:
        network: the identity network (or a callable with its forward's signature).
        points: (B, N, 3) canonical frame, NPHM units.
        codes: (B, D) identity codes.
        create_graph: keep the gradient's graph so a loss on it can be backpropagated.
        dense: use the dense evaluation path.

    Returns:
        sdf (B, N) and d sdf / d x (B, N, 3), NPHM units per unit (1 for a true SDF).
    """
    if isinstance(network, IdentityNetwork) and not dense:
        sdf, gradient = network.sdf_and_gradient(points, codes)
        return sdf, gradient if create_graph else gradient.detach()
    return autograd_sdf_with_gradient(network, points, codes, create_graph, dense)


def autograd_sdf_with_gradient(
    network, points: torch.Tensor, codes: torch.Tensor, create_graph: bool = True, dense: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """``sdf_with_gradient`` by autograd: the gradient of ``network``'s forward, and with
    ``create_graph`` a double backward for a loss on it (the reference for the explicit path).

    Args as ``sdf_with_gradient``; a ``points`` tensor that already requires grad is used
    as is, otherwise a detached copy is made to require it.
    """
    if not points.requires_grad:
        points = points.detach().requires_grad_(True)
    sdf = network(points, codes, dense=dense)
    (gradient,) = torch.autograd.grad(sdf.sum(), points, create_graph=create_graph)
    return sdf, gradient
