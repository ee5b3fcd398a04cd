"""As-rigid-as-possible deformation energy with per-vertex rotations (Sorkine & Alexa 2007).

    E(x, R) = sum_v sum_{u in N(v)} || (x_v - x_u) - R_v (r_v - r_u) ||^2

for rest positions r, deformed positions x and one rotation R_v per vertex. For fixed x
the best R_v is closed-form (an SVD of a 3x3 covariance per vertex); for fixed R the energy
is quadratic in x. Uniform edge weights.
"""
from __future__ import annotations

import numpy as np
import torch


def directed_edges(faces: np.ndarray) -> np.ndarray:
    """(2E, 2) int64 each undirected mesh edge in both directions (v, u)."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique = np.unique(edges, axis=0)
    return np.concatenate([unique, unique[:, ::-1]]).astype(np.int64)


def best_rotations(rest: torch.Tensor, deformed: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """(V, 3, 3) per-vertex rotations minimising the ARAP energy for fixed positions.

    Args:
        rest: (V, 3) rest positions; deformed: (V, 3) current positions.
        edges: (2E, 2) directed edges (v, u).
    """
    v, u = edges[:, 0], edges[:, 1]
    rest_edges, new_edges = rest[v] - rest[u], deformed[v] - deformed[u]
    covariance = torch.zeros(rest.shape[0], 3, 3, dtype=rest.dtype, device=rest.device)
    covariance.index_add_(0, v, new_edges[:, :, None] * rest_edges[:, None, :])
    left, _, right_t = torch.linalg.svd(covariance)
    # Flip the last singular direction where the orthogonal fit is a reflection.
    sign = torch.sign(torch.linalg.det(left @ right_t))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    fix = torch.ones(rest.shape[0], 3, dtype=rest.dtype, device=rest.device)
    fix[:, 2] = sign
    return left @ (fix[:, :, None] * right_t)


def rotated_rest_edges(rest: torch.Tensor, rotations: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """(2E, 3) the rest edges turned by their first vertex's rotation, R_v (r_v - r_u).

    Fixed while the rotations are, so an optimiser that holds them between closed-form
    updates computes these once per update rather than once per energy evaluation.
    """
    v, u = edges[:, 0], edges[:, 1]
    return torch.einsum("eij,ej->ei", rotations[v], rest[v] - rest[u])


def arap_energy(deformed: torch.Tensor, edge_targets: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Scalar ARAP energy (sum over directed edges), differentiable in ``deformed``.

    Args:
        deformed: (V, 3) current positions.
        edge_targets: (2E, 3) from :func:`rotated_rest_edges`.
        edges: (2E, 2) directed edges (v, u).
    """
    v, u = edges[:, 0], edges[:, 1]
    return ((deformed[v] - deformed[u] - edge_targets) ** 2).sum()
