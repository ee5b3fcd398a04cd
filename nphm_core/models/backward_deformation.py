"""The ImFace-style baseline: a backward deformation into a global identity SDF.

NPHM (and NPM) deform forward: a canonical point moves to x_c + F(x_c) in the posed space,
so evaluating the posed SDF at an observed point needs the root x_c of that map. ImFace
(Zheng et al., CVPR 2022) deforms backward: a network conditioned on the expression (and
identity) maps an observed point straight into the canonical space, where the identity
SDF is read,

    SDF_posed(x) = SDF_id(x + B(x, z_ex, z_id_hat); z_id),

so fitting and meshing the posed head need no root finding. The deformation B is the
forward model's MLP (:class:`~nphm_core.models.expression_network.ExpressionNetwork`)
reading posed points; what differs is the direction and the supervision: it is trained on
surface points of the posed scans (their posed SDF is 0) and on the correspondence pairs
read from posed to neutral. ImFace also learns its identity space through the
deformation; here the identity network is NPM's, trained on the canonical scans, so that
the comparison with NPM isolates the direction of the deformation (see
:data:`~nphm_core.models.config.BACKWARD_MODELS`).

All points are in the canonical frame, NPHM units.
"""

from __future__ import annotations

import numpy as np
import torch

from nphm_core.models.expression_network import ExpressionNetwork
from nphm_core.models.identity_model import batched_field, mesh_coarse_resolution
from nphm_core.models.identity_network import IdentityNetwork
from nphm_core.models.marching import ExtractedMesh, extract_mesh


def posed_sdf(
    identity: IdentityNetwork,
    identity_codes: torch.Tensor,
    backward: ExpressionNetwork,
    expression_codes: torch.Tensor,
    identity_features: torch.Tensor,
    points: torch.Tensor,
) -> torch.Tensor:
    """(B, N) SDF of the posed heads at posed points: SDF_id(x + B(x)).

    Args:
        identity: the identity SDF network.
        identity_codes: (B, D) identity codes.
        backward: the backward deformation (posed -> canonical offsets).
        expression_codes: (B, expression_dim) expression codes.
        identity_features: (B, F) the identity description the deformation reads
            (:meth:`IdentityNetwork.identity_features` of ``identity_codes``).
        points: (B, N, 3) float posed points.
    """
    canonical = backward.deform(points, expression_codes, identity_features)
    return identity(canonical, identity_codes)


def reconstruct_posed(
    identity: IdentityNetwork,
    identity_code: torch.Tensor,
    backward: ExpressionNetwork,
    expression_code: torch.Tensor,
    bounds: np.ndarray,
    resolution: int,
) -> ExtractedMesh:
    """Marching-cubes mesh of one posed head's SDF (coarse to fine) in the box ``bounds``.

    Args:
        identity_code: (D,) and expression_code: (expression_dim,) the head's codes.
        bounds: (2, 3) box corners, canonical frame (the identity model's box).
        resolution: points per side of the finest lattice.
    """
    codes, expression = identity_code[None], expression_code[None]
    with torch.no_grad():
        features = identity.identity_features(codes)
    field = batched_field(
        lambda points: posed_sdf(identity, codes, backward, expression, features, points), codes.device
    )
    return extract_mesh(
        field, bounds[0], bounds[1], resolution, coarse_resolution=mesh_coarse_resolution(resolution)
    )
