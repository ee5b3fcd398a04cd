"""The identity basis: designed anatomical variations and seeded bumps, made orthogonal
(displacement fields on (N, 3) design-frame points, metres)."""
from __future__ import annotations

import numpy as np
import trimesh

from nphm_core.sources.synthetic_head.design import EYE_CENTRE, mirror_x, smoothstep
from nphm_core.sources.synthetic_head.surface import HeadParts

# Displacement fields: (N, 3) design-frame points in, (N, 3) displacements (metres) out.


def kernel(points: np.ndarray, centre: np.ndarray, support: np.ndarray) -> np.ndarray:
    """(N,) smooth compact weight: 1 at ``centre``, 0 outside the ellipsoid ``support``."""
    local = (points - centre) / support
    return np.clip(1.0 - np.einsum("ij,ij->i", local, local), 0.0, None) ** 3


def side_sign(x: np.ndarray) -> np.ndarray:
    """(N,) smooth sign of x (+1 on the subject's left), for mirrored displacements."""
    return np.tanh(x / 0.003)


def _paired_field(centre, support, vector):
    """Mirror-symmetric pair of bumps: ``vector`` around ``centre`` (left side) and the
    mirror image on the right."""
    centre, support, vector = (np.asarray(a, dtype=np.float64) for a in (centre, support, vector))

    def field(points):
        displacement = kernel(mirror_x(points), centre, support)[:, None] * vector
        displacement[:, 0] *= side_sign(points[:, 0])
        return displacement

    return field


def _single_field(centre, support, vector):
    """One bump moving the points around ``centre`` by ``vector`` (no mirror image)."""
    centre, support, vector = (np.asarray(a, dtype=np.float64) for a in (centre, support, vector))
    return lambda points: kernel(points, centre, support)[:, None] * vector


def _linear_field(matrix, origin, mask=None):
    """Linear field (points - origin) @ matrix.T, optionally faded by ``mask(points)``."""
    matrix, origin = np.asarray(matrix, dtype=np.float64), np.asarray(origin, dtype=np.float64)

    def field(points):
        displacement = (points - origin) @ matrix.T
        if mask is not None:
            displacement *= mask(points)[:, None]
        return displacement

    return field


def _field_on_mesh(field, vertices, parts):
    """(V, 3) displacements of ``field`` on the mesh; each eyeball gets the field's affine
    approximation at its centre, so it moves and scales without denting."""
    displacement = field(vertices)
    step = 1e-3
    probes = np.vstack([np.zeros(3), step * np.eye(3), -step * np.eye(3)])
    for eye, centre in parts.eyes():
        values = field(centre + probes)
        jacobian = ((values[1:4] - values[4:7]) / (2.0 * step)).T
        displacement[eye] = values[0] + (vertices[eye] - centre) @ jacobian.T
    return displacement


# Identity basis.

_HEAD_CENTRE = np.array([0.0, -0.010, 0.0])
_IDENTITY_EAR = np.array([0.078, 0.0, -0.022])
_IDENTITY_EAR_SUPPORT = np.array([0.02, 0.045, 0.035])


def _neck_mask(points):
    return smoothstep((-0.095 - points[:, 1]) / 0.025)


def _ear_size(points):
    """Both ears grow about their centres by 8 % of their size."""
    folded = mirror_x(points)
    local = folded - _IDENTITY_EAR
    local[:, 0] *= side_sign(points[:, 0])
    return kernel(folded, _IDENTITY_EAR, _IDENTITY_EAR_SUPPORT)[:, None] * local * 0.08


def _nose_tip_size(points):
    """The nose tip grows about its centre."""
    centre = np.array([0.0, -0.017, 0.108])
    return kernel(points, centre, np.array([0.013, 0.013, 0.015]))[:, None] * (points - centre) * 0.15


def _lower_face_drop(points):
    """Everything below the nose moves down by up to 3 mm (a longer lower face)."""
    displacement = np.zeros_like(points)
    displacement[:, 1] = -0.003 * smoothstep((-0.02 - points[:, 1]) / 0.085)
    return displacement


def _face_twist(points):
    """The left half of the face comes forward, the right goes back (asymmetry)."""
    displacement = np.zeros_like(points)
    face = kernel(points, np.array([0.0, -0.02, 0.07]), np.array([0.09, 0.1, 0.08]))
    displacement[:, 2] = 0.03 * points[:, 0] * face
    return displacement


def _eye_height_asymmetry(points):
    """The left eye region up, the right down, by 1 mm."""
    both_up = _paired_field(EYE_CENTRE, [0.022, 0.022, 0.03], [0.0, 0.001, 0.0])(points)
    return both_up * side_sign(points[:, 0])[:, None]


def _designed_identity_fields():
    """Anatomical variations, each displacement field at one standard deviation."""
    axes = np.eye(3)
    eye_support = [0.022, 0.022, 0.030]
    return [
        # Overall size, width, height, depth, lower-face length.
        _linear_field(0.028 * axes, _HEAD_CENTRE),
        _linear_field(0.020 * np.diag([1.0, 0.0, 0.0]), _HEAD_CENTRE),
        _linear_field(0.020 * np.diag([0.0, 1.0, 0.0]), _HEAD_CENTRE),
        _linear_field(0.020 * np.diag([0.0, 0.0, 1.0]), _HEAD_CENTRE),
        _lower_face_drop,
        # Jaw width, chin projection, height and width.
        _paired_field([0.052, -0.075, 0.0], [0.03, 0.035, 0.04], [0.003, 0.0, 0.0]),
        _single_field([0.0, -0.09, 0.09], [0.03, 0.03, 0.035], [0.0, 0.0, 0.003]),
        _single_field([0.0, -0.10, 0.08], [0.03, 0.025, 0.035], [0.0, -0.0025, 0.0]),
        _paired_field([0.012, -0.092, 0.085], [0.02, 0.02, 0.025], [0.0015, 0.0, 0.0]),
        # Nose projection, length, width, bridge height, tip size, bridge width.
        _single_field([0.0, -0.015, 0.112], [0.016, 0.025, 0.025], [0.0, 0.0, 0.003]),
        _single_field([0.0, -0.020, 0.110], [0.016, 0.018, 0.025], [0.0, -0.0025, 0.0]),
        _paired_field([0.013, -0.022, 0.100], [0.011, 0.012, 0.014], [0.0018, 0.0, 0.0]),
        _single_field([0.0, 0.002, 0.100], [0.009, 0.020, 0.020], [0.0, 0.0, 0.002]),
        _nose_tip_size,
        _paired_field([0.008, 0.005, 0.095], [0.008, 0.020, 0.015], [0.0012, 0.0, 0.0]),
        # Cheekbones, brow ridge, forehead slope, cranium height, occiput, cranium width.
        _paired_field([0.047, -0.006, 0.064], [0.025, 0.020, 0.030], [0.0018, 0.0005, 0.0018]),
        _paired_field([0.030, 0.030, 0.090], [0.030, 0.015, 0.025], [0.0, 0.0, 0.002]),
        _single_field([0.0, 0.075, 0.080], [0.07, 0.045, 0.05], [0.0, 0.0, 0.004]),
        _single_field([0.0, 0.120, 0.0], [0.10, 0.07, 0.12], [0.0, 0.005, 0.0]),
        _single_field([0.0, 0.020, -0.100], [0.08, 0.08, 0.06], [0.0, 0.0, -0.005]),
        _paired_field([0.070, 0.050, -0.010], [0.04, 0.06, 0.08], [0.004, 0.0, 0.0]),
        # Eye spacing, height and depth.
        _paired_field(EYE_CENTRE, eye_support, [0.0015, 0.0, 0.0]),
        _paired_field(EYE_CENTRE, eye_support, [0.0, 0.0015, 0.0]),
        _paired_field(EYE_CENTRE, eye_support, [0.0, 0.0, 0.0015]),
        # Upper and lower lip fullness, mouth width and height.
        _single_field([0.0, -0.046, 0.100], [0.028, 0.011, 0.016], [0.0, 0.0, 0.0015]),
        _single_field([0.0, -0.060, 0.098], [0.026, 0.011, 0.016], [0.0, 0.0, 0.0015]),
        _paired_field([0.024, -0.053, 0.088], [0.015, 0.015, 0.020], [0.002, 0.0, 0.0]),
        _single_field([0.0, -0.052, 0.090], [0.040, 0.022, 0.040], [0.0, 0.002, 0.0]),
        # Ear protrusion, size and height.
        _paired_field(_IDENTITY_EAR, _IDENTITY_EAR_SUPPORT, [0.003, 0.0, 0.0]),
        _ear_size,
        _paired_field(_IDENTITY_EAR, _IDENTITY_EAR_SUPPORT, [0.0, 0.003, 0.0]),
        # Neck width and depth.
        _linear_field(0.05 * np.diag([1.0, 0.0, 0.0]), _HEAD_CENTRE, _neck_mask),
        _linear_field(0.05 * np.diag([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -0.01]), _neck_mask),
        # Cheek fullness, midface projection, temples, forehead height, jaw angle height.
        _paired_field([0.050, -0.045, 0.050], [0.025, 0.030, 0.035], [0.003, 0.0, 0.001]),
        _single_field([0.0, -0.010, 0.090], [0.05, 0.05, 0.04], [0.0, 0.0, 0.003]),
        _paired_field([0.065, 0.035, 0.040], [0.020, 0.030, 0.035], [0.002, 0.0, 0.0]),
        _single_field([0.0, 0.060, 0.070], [0.07, 0.05, 0.06], [0.0, 0.003, 0.0]),
        _paired_field([0.050, -0.080, 0.0], [0.03, 0.03, 0.04], [0.0, -0.003, 0.0]),
        # Small asymmetries: nose deviation, chin shift, one ear, a face twist, eye
        # heights, cranium shift.
        _single_field([0.0, -0.010, 0.105], [0.015, 0.030, 0.025], [0.0012, 0.0, 0.0]),
        _single_field([0.0, -0.090, 0.080], [0.03, 0.03, 0.04], [0.0015, 0.0, 0.0]),
        _single_field(_IDENTITY_EAR, _IDENTITY_EAR_SUPPORT, [0.0015, 0.0, 0.0]),
        _face_twist,
        _eye_height_asymmetry,
        _single_field([0.0, 0.080, -0.030], [0.09, 0.08, 0.10], [0.002, 0.0, 0.0]),
    ]


def _random_identity_fields(head_vertices, head_normals, rng, count):
    """``count`` smooth random bumps along the surface normal (85 % mirror pairs), with
    amplitudes falling from 1.5 mm."""
    eligible = np.flatnonzero(head_vertices[:, 1] > -0.140)
    fields = []
    for index in range(count):
        vertex = rng.choice(eligible)
        support = np.full(3, rng.uniform(0.015, 0.035))
        centre, direction = head_vertices[vertex], head_normals[vertex] * 0.0015 * 0.97**index
        if rng.random() < 0.85:
            to_left = np.array([1.0 if centre[0] >= 0 else -1.0, 1.0, 1.0])
            fields.append(_paired_field(centre * to_left, support, direction * to_left))
        else:
            fields.append(_single_field(centre, support, 0.6 * direction))
    return fields


def identity_basis(
    vertices: np.ndarray, faces: np.ndarray, parts: HeadParts, rng: np.random.Generator, num_shape: int
) -> np.ndarray:
    """(V, 3, num_shape) float64 orthogonal identity components of decreasing variance.

    The designed and random fields (each at one standard deviation, more of them than
    ``num_shape``) span the identity distribution; an SVD turns them into principal
    components scaled by their standard deviations, so N(0, 1) coefficients reproduce it.
    """
    head_vertices = vertices[parts.head]
    head_faces = faces[faces.max(axis=1) < parts.head.stop]
    head_normals = trimesh.Trimesh(head_vertices, head_faces, process=False).vertex_normals
    fields = _designed_identity_fields()
    fields += _random_identity_fields(head_vertices, head_normals, rng, max(num_shape - len(fields), 0) + 20)
    raw = np.stack([_field_on_mesh(field, vertices, parts).reshape(-1) for field in fields], axis=1)
    left, singular, _ = np.linalg.svd(raw, full_matrices=False)
    components = left[:, :num_shape] * singular[:num_shape]
    # SVD signs are arbitrary: make each component's largest entry positive.
    flip = np.sign(components[np.argmax(np.abs(components), axis=0), np.arange(components.shape[1])])
    return (components * flip).reshape(len(vertices), 3, -1)


