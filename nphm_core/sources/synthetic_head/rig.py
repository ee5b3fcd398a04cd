"""The rig: FLAME's joints and their regressor, skinning weights and the jaw corrective."""
from __future__ import annotations

import numpy as np
import scipy.sparse
from scipy.optimize import nnls
from scipy.spatial import cKDTree

from nphm_core.scans.morphable import Region
from nphm_core.sources.synthetic_head.design import MIRROR, smoothstep
from nphm_core.sources.synthetic_head.identity_basis import kernel, side_sign
from nphm_core.sources.synthetic_head.surface import HeadParts, jaw_side_of

# Skinning: joints, regressor, weights.

_ROOT_JOINT = np.array([0.0, -0.160, -0.004])
_NECK_JOINT = np.array([0.0, -0.062, -0.016])
_JAW_JOINT = np.array([0.0, -0.010, 0.012])
"""Intended joints (design frame): the root at the neck base, the neck joint at the top of
the neck, the jaw joint between the temporomandibular joints (in front of and below the
ears). The eye joints are the eyeball centres."""


def jaw_skinning_weight(vertices: np.ndarray, parts: HeadParts) -> np.ndarray:
    """(V,) jaw skinning weight before the neck/global split (0 on the eyeballs)."""
    y, z = vertices[:, 1], vertices[:, 2]
    # Broad fall-offs behind the jaw joint and under the jaw: the skin there stretches
    # instead of folding when the mandible swings down and back.
    ahead_of_ears = smoothstep((z + 0.008) / 0.055)
    jaw_underside = -0.082 - 0.30 * z
    above_neck = smoothstep((y - (jaw_underside - 0.060)) / 0.060)
    weight = jaw_side_of(vertices) * ahead_of_ears * above_neck
    weight[parts.left_eye] = 0.0
    weight[parts.right_eye] = 0.0
    return weight


def skinning_weights(vertices: np.ndarray, parts: HeadParts, jaw_weight: np.ndarray) -> np.ndarray:
    """(V, 5) float64 weights, rows sum to one: eyeballs -> eye joints, lower lip, chin
    and jaw -> jaw, lower neck -> global, everything else -> neck."""
    global_share = smoothstep((-0.118 - vertices[:, 1]) / 0.035)
    weights = np.zeros((len(vertices), 5))
    weights[:, 0] = global_share
    weights[:, 1] = (1.0 - global_share) * (1.0 - jaw_weight)
    weights[:, 2] = (1.0 - global_share) * jaw_weight
    for joint, (eye, _) in zip((3, 4), parts.eyes()):
        weights[eye] = 0.0
        weights[eye, joint] = 1.0
    return weights


def _regressor_row(points, target):
    """(K,) non-negative weights, summing to one, whose weighted mean of ``points`` (K, 3)
    is ``target`` (3,): a basic non-negative least-squares solution, so only a handful
    are non-zero. ``target`` must lie in the points' convex hull."""
    offsets_cm = (points - target).T * 100.0
    system = np.vstack([offsets_cm, np.full(len(points), 10.0)])
    weights, _ = nnls(system, np.array([0.0, 0.0, 0.0, 10.0]))
    return weights / weights.sum()


def joint_regressor(vertices: np.ndarray, regions: np.ndarray, parts: HeadParts) -> scipy.sparse.csr_matrix:
    """(5, V) csr regressor, rows sum to one (design-frame vertices in, joints out).

    Midline joints average mirror pairs of vertices, so they stay on the symmetry plane.
    """
    head = vertices[parts.head]
    partners = cKDTree(head).query(head * MIRROR)[1]
    pair_centres = 0.5 * (head + head[partners])
    x, y, z = head.T
    candidates_of = (
        (y > -0.168) & (y < -0.150),
        (np.abs(y - _NECK_JOINT[1]) < 0.010) & (regions[parts.head] != Region.MOUTH),
        (np.abs(y - _JAW_JOINT[1]) < 0.010) & (np.abs(z - _JAW_JOINT[2]) < 0.012) & (np.abs(x) > 0.040),
    )
    rows, cols, values = [], [], []
    for joint, (mask, target) in enumerate(zip(candidates_of, (_ROOT_JOINT, _NECK_JOINT, _JAW_JOINT))):
        candidates = np.flatnonzero(mask)
        pair_weights = _regressor_row(pair_centres[candidates], target)
        for members in (candidates, partners[candidates]):
            rows.append(np.full(len(candidates), joint))
            cols.append(members)
            values.append(0.5 * pair_weights)
    for joint, (eye, centre) in zip((3, 4), parts.eyes()):
        candidates = np.arange(eye.start, eye.stop)
        rows.append(np.full(len(candidates), joint))
        cols.append(candidates)
        values.append(_regressor_row(vertices[candidates], centre))
    regressor = scipy.sparse.csr_matrix(
        (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(5, len(vertices)),
    )
    regressor.eliminate_zeros()
    return regressor


# ---------------------------------------------------------------------------------------
# Pose correctives.

_JAW_FEATURE_SIN = (9 + 7, 9 + 5)
"""Pose-feature entries of the jaw joint's (R - I) that carry sin(angle) of a rotation
about x: (2, 1) = +sin and (1, 2) = -sin (joint 2 -> features 9..17, row-major)."""


def jaw_correctives(vertices: np.ndarray, jaw_weight: np.ndarray) -> np.ndarray:
    """(V, 3, 36) float64 posedirs: zero except a jaw-opening corrective.

    Opening the jaw by an angle a about x adds sin(a) times a field that pulls the
    stretched cheek skin around the mouth corners inwards (up to 4 mm per radian) and the
    skin under the chin forwards (up to 2 mm per radian).
    """
    x, z = vertices[:, 0], vertices[:, 2]
    stretched = 4.0 * jaw_weight * (1.0 - jaw_weight)
    lateral = smoothstep((np.abs(x) - 0.018) / 0.02) * smoothstep((z - 0.02) / 0.03)
    field = np.zeros_like(vertices)
    field[:, 0] = -0.004 * side_sign(x) * stretched * lateral
    under_chin = kernel(vertices, np.array([0.0, -0.100, 0.060]), np.array([0.035, 0.025, 0.035]))
    field[:, 2] = 0.002 * under_chin * jaw_weight
    posedirs = np.zeros((len(vertices), 3, 36))
    plus, minus = _JAW_FEATURE_SIN
    posedirs[:, :, plus] = 0.5 * field
    posedirs[:, :, minus] = -0.5 * field
    return posedirs


