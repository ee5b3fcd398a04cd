"""The head surface: the SDF meshed on a rectilinear grid, decimated, the eyeballs, the
assembled mesh and its vertex regions (design frame, metres)."""
from __future__ import annotations

import dataclasses
import logging

import numpy as np
import trimesh
from skimage.measure import marching_cubes

from nphm_core.scans.morphable import Region
from nphm_core.sources.synthetic_head.design import (
    EYE_RADIUS,
    EYEBALL_CENTRE,
    MIRROR,
    MOUTH_HALF_WIDTH,
    MOUTH_INTERIOR_DEPTH,
    STOMION,
    bend_to_arch,
    sigmoid,
    slot_centre_and_gap,
    smoothstep,
)
from nphm_core.sources.synthetic_head.sdf import SDF_CLAMP, head_sd, mouth_slot_sd

_LOG = logging.getLogger(__name__)


# Surface extraction on a rectilinear grid, fine over the face and coarse behind it.

_GRID_AXES = (
    # (low, high, [(fine_low, fine_high, fine_spacing), ...], coarse spacing), metres.
    (-0.100, 0.100, [(-0.050, 0.050, 0.0009)], 0.0016),
    (-0.178, 0.142, [(-0.112, 0.046, 0.0009)], 0.0022),
    (-0.122, 0.136, [(0.052, 0.136, 0.0009), (-0.050, 0.045, 0.0016)], 0.0025),
)
_BLOCK = 4
"""Grid nodes per block edge: the SDF is first sampled at block corners, then exactly only
in blocks that may contain the surface; the others keep their corner value."""
_TILE = 16
"""Grid nodes per tile edge: the unit of spatially coherent SDF batches."""
_FINE_CLAMP = 0.004
"""Clamp for the exact samples near the surface: marching cubes uses a few voxels only."""
_HEAD_FACE_COUNT = 24000
"""Triangles of the decimated head surface (about half as many vertices)."""


def _axis_coordinates(low, high, fine_bands, coarse_spacing):
    """(4m + 1,) increasing grid coordinates whose spacing shrinks smoothly in fine bands."""
    probe = np.linspace(low, high, 4001)
    spacing = np.full_like(probe, coarse_spacing)
    ramp = 0.006
    for band_low, band_high, fine in fine_bands:
        inside = np.clip(np.minimum(probe - band_low, band_high - probe) / ramp + 0.5, 0.0, 1.0)
        spacing = np.minimum(spacing, coarse_spacing + (fine - coarse_spacing) * inside)
    cumulative = np.concatenate([[0.0], np.cumsum(np.diff(probe) / spacing[1:])])
    count = int(np.ceil(cumulative[-1] / _BLOCK)) * _BLOCK + 1
    return np.interp(np.linspace(0.0, cumulative[-1], count), cumulative, probe)


def _head_sd_at_nodes(axes, index, clamp):
    """(N,) SDF at the grid nodes ``index`` (3 arrays of (N,) node indices), in tiles."""
    tile_key = np.ravel_multi_index(tuple(i // _TILE for i in index), tuple(len(a) // _TILE + 1 for a in axes))
    order = np.argsort(tile_key, kind="stable")
    points = np.stack([axes[k][index[k][order]] for k in range(3)], axis=1)
    splits = np.flatnonzero(np.diff(tile_key[order])) + 1
    values = np.empty(len(order))
    values[order] = np.concatenate([head_sd(chunk, clamp) for chunk in np.split(points, splits)])
    return values


def _sample_head_sdf(axes):
    """(nx, ny, nz) float32 SDF on the grid: exact near the surface, blockwise elsewhere."""
    shape = tuple(len(axis) for axis in axes)
    corner_axes = [axis[::_BLOCK] for axis in axes]
    corner_shape = tuple(len(axis) for axis in corner_axes)
    every_corner = np.unravel_index(np.arange(np.prod(corner_shape)), corner_shape)
    corners = _head_sd_at_nodes(corner_axes, every_corner, SDF_CLAMP).reshape(corner_shape)

    # A block may hold surface only if a corner is within (about) a block diagonal of it.
    nearest_corner = np.abs(corners)
    for axis in range(3):
        nearest_corner = np.minimum(np.delete(nearest_corner, -1, axis), np.delete(nearest_corner, 0, axis))
    edges = [np.diff(axis) for axis in corner_axes]
    diagonal = np.sqrt(edges[0][:, None, None] ** 2 + edges[1][None, :, None] ** 2 + edges[2][None, None, :] ** 2)
    near_surface = nearest_corner < 1.1 * diagonal

    values, active = corners, near_surface
    for axis in range(3):
        values = np.repeat(values, _BLOCK, axis=axis)
        active = np.repeat(active, _BLOCK, axis=axis)
    values = values[: shape[0], : shape[1], : shape[2]].astype(np.float32)
    exact = np.zeros(shape, dtype=bool)
    exact[:-1, :-1, :-1] = active
    # Nodes on a block's far faces belong to it too.
    exact[1:, :, :] |= exact[:-1, :, :].copy()
    exact[:, 1:, :] |= exact[:, :-1, :].copy()
    exact[:, :, 1:] |= exact[:, :, :-1].copy()
    index = np.nonzero(exact)
    values[index] = _head_sd_at_nodes(axes, index, _FINE_CLAMP)
    return values


def _signed_volume(vertices, faces):
    corners = vertices[faces]
    return float(np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum() / 6.0)


def _marching_cubes_surface():
    """Fine closed mesh of the head SDF: (N, 3) float64 metres, (F, 3) int64 outward."""
    axes = [_axis_coordinates(*axis) for axis in _GRID_AXES]
    grid_vertices, faces, _, _ = marching_cubes(_sample_head_sdf(axes), 0.0)
    vertices = np.stack([np.interp(grid_vertices[:, k], np.arange(len(axes[k])), axes[k]) for k in range(3)], axis=1)
    faces = faces.astype(np.int64)
    if _signed_volume(vertices, faces) < 0:
        faces = faces[:, ::-1].copy()
    return vertices, faces


def _decimation_importance(vertices):
    """(N,) weight > 0 per vertex: how strongly the decimation keeps detail there.

    The face keeps far more vertices than the scalp and the neck, and the rows of the eyes
    and the mouth, whose painted edges need small triangles, more still.
    """
    x, y, z = vertices.T
    front = smoothstep(z / 0.06) * smoothstep((0.085 - y) / 0.03) * smoothstep((y + 0.125) / 0.02)
    feature_rows = np.exp(-0.5 * ((y - 0.016) / 0.022) ** 2) + np.exp(-0.5 * ((y + 0.052) / 0.014) ** 2)
    features = (front * smoothstep((z - 0.06) / 0.02) * np.clip(feature_rows, 0.0, 1.0)
                * smoothstep((0.07 - np.abs(x)) / 0.02))
    return np.exp(3.0 * front + 1.5 * features)


def _decimate(vertices, faces, face_count):
    """Quadric edge collapse to ``face_count`` triangles, denser over the face."""
    import fast_simplification

    # A quick uniform pass first: the weighted pass is the slow one.
    coarse_vertices, coarse_faces = fast_simplification.simplify(vertices, faces, target_count=4 * face_count)
    # pymeshlab bundles an old libsqlite3; loading the interpreter's sqlite3 first keeps
    # later users of sqlite3 in this process (DVC, DVCLive) working.
    import sqlite3  # noqa: F401

    try:
        import pymeshlab
    except ImportError:
        _LOG.warning("pymeshlab is not installed: decimating uniformly, the face gets fewer vertices")
        return fast_simplification.simplify(coarse_vertices, coarse_faces, target_count=face_count)
    mesh_set = pymeshlab.MeshSet()
    mesh_set.add_mesh(pymeshlab.Mesh(
        vertex_matrix=coarse_vertices, face_matrix=coarse_faces.astype(np.int32),
        v_scalar_array=_decimation_importance(coarse_vertices),
    ))
    mesh_set.meshing_decimation_quadric_edge_collapse(
        targetfacenum=face_count, qualityweight=True, preservetopology=True,
        optimalplacement=True, planarquadric=True, qualitythr=0.4,
    )
    mesh = mesh_set.current_mesh()
    return np.asarray(mesh.vertex_matrix(), dtype=np.float64), np.asarray(mesh.face_matrix(), dtype=np.int64)


def _head_surface():
    """The head without eyeballs: (H, 3) float64 vertices (design frame, metres) and
    (F, 3) int64 outward triangles."""
    vertices, faces = _decimate(*_marching_cubes_surface(), _HEAD_FACE_COUNT)
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    mesh.remove_unreferenced_vertices()
    if not mesh.is_watertight:
        _LOG.warning("synthetic head surface is not watertight after decimation")
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


# Eyeballs: latitude rings about the gaze axis (+z) crowd at the pupil and iris edges so
# that vertex colours give crisp edges.

PUPIL_ANGLE = 0.17
"""Polar angle (radians from the gaze axis) of the pupil edge, about 2 mm."""
IRIS_ANGLE = 0.50
"""Polar angle of the iris edge (limbus), about 6 mm radius."""
_CORNEA_RADIUS = 0.0078
"""Radius of the corneal sphere that bulges (about 1 mm) over the iris."""
_EYEBALL_STRETCH = np.array([1.09, 1.0, 1.0])
"""The eyeball is a little wider than tall, so the sclera fills the corners of the lid
opening (which is wider than a 24 mm eyeball)."""
_EYE_RING_ANGLES = np.array([
    0.07, 0.14, 0.16, 0.18, 0.24, 0.32, 0.40, 0.46, 0.49, 0.51, 0.54, 0.62,
    0.74, 0.90, 1.10, 1.35, 1.65, 2.00, 2.40, 2.80,
])
_EYE_RING_SEGMENTS = 40


def _eyeball_mesh(centre):
    """Closed eyeball around ``centre`` gazing along +z.

    Returns:
        vertices: (M, 3) float64, design frame, metres.
        faces: (K, 3) int64, outward.
        polar: (M,) float64 angle of each vertex from the gaze axis, radians.
    """
    azimuth = np.linspace(0.0, 2.0 * np.pi, _EYE_RING_SEGMENTS, endpoint=False)
    theta, phi = np.meshgrid(_EYE_RING_ANGLES, azimuth, indexing="ij")
    polar = np.concatenate([[0.0], theta.ravel(), [np.pi]])
    around = np.concatenate([[0.0], phi.ravel(), [0.0]])
    directions = np.stack([np.sin(polar) * np.cos(around), np.sin(polar) * np.sin(around), np.cos(polar)], axis=1)
    # The eyeball is the union of the scleral sphere and a corneal sphere that meets it at
    # the limbus: distance from the centre to the corneal sphere along each direction.
    limbus_radius = EYE_RADIUS * np.sin(IRIS_ANGLE)
    cornea_offset = EYE_RADIUS * np.cos(IRIS_ANGLE) - np.sqrt(_CORNEA_RADIUS**2 - limbus_radius**2)
    off_axis = cornea_offset * np.sin(polar)
    to_cornea = cornea_offset * np.cos(polar) + np.sqrt(np.maximum(_CORNEA_RADIUS**2 - off_axis**2, 0.0))
    vertices = centre + np.maximum(EYE_RADIUS, to_cornea)[:, None] * directions * _EYEBALL_STRETCH

    segments = _EYE_RING_SEGMENTS
    ring_start = 1 + segments * np.arange(len(_EYE_RING_ANGLES))
    step = np.arange(segments)
    following = (step + 1) % segments
    front_cap = np.stack([np.zeros(segments, dtype=np.int64), ring_start[0] + step, ring_start[0] + following], axis=1)
    back_pole = np.full(segments, len(vertices) - 1)
    back_cap = np.stack([back_pole, ring_start[-1] + following, ring_start[-1] + step], axis=1)
    here = (ring_start[:-1, None] + step[None]).ravel()
    beside = (ring_start[:-1, None] + following[None]).ravel()
    bands = np.concatenate([
        np.stack([here, here + segments, beside + segments], axis=1),
        np.stack([here, beside + segments, beside], axis=1),
    ])
    return vertices, np.concatenate([front_cap, bands, back_cap]).astype(np.int64), polar


# The assembled mesh and its regions.


@dataclasses.dataclass(frozen=True)
class HeadParts:
    """Vertex ranges of the assembled mesh: the head surface, then the two eyeballs.

    ``eye_polar`` is (V,) float64: for eyeball vertices the angle from the gaze axis
    (radians), NaN for head vertices.
    """

    head: slice
    left_eye: slice
    right_eye: slice
    eye_polar: np.ndarray

    def eyes(self):
        """(vertex slice, (3,) eyeball centre) for the left, then the right eyeball."""
        return ((self.left_eye, EYEBALL_CENTRE), (self.right_eye, EYEBALL_CENTRE * MIRROR))


def assemble_mesh() -> tuple[np.ndarray, np.ndarray, HeadParts]:
    """Head surface and eyeballs: (V, 3) float64 design frame, (F, 3) int64, parts."""
    head_vertices, head_faces = _head_surface()
    left_vertices, eye_faces, left_polar = _eyeball_mesh(EYEBALL_CENTRE)
    right_vertices, _, right_polar = _eyeball_mesh(EYEBALL_CENTRE * MIRROR)
    head_count, eye_count = len(head_vertices), len(left_vertices)
    vertices = np.concatenate([head_vertices, left_vertices, right_vertices])
    faces = np.concatenate([head_faces, eye_faces + head_count, eye_faces + head_count + eye_count])
    parts = HeadParts(
        head=slice(0, head_count),
        left_eye=slice(head_count, head_count + eye_count),
        right_eye=slice(head_count + eye_count, head_count + 2 * eye_count),
        eye_polar=np.concatenate([np.full(head_count, np.nan), left_polar, right_polar]),
    )
    return vertices, faces, parts


def _neck_line(z):
    """(N,) y below which the surface is neck: under the jaw, rising towards the nape."""
    return -0.088 - 0.33 * z


def on_mouth_slot(vertices: np.ndarray) -> np.ndarray:
    """(V,) bool: on the carved slot walls or the oral cavity (or inside them)."""
    return mouth_slot_sd(vertices) < 0.0008


def _mouth_interior(vertices):
    """(V,) bool: slot walls and oral cavity behind the inner lips."""
    return on_mouth_slot(vertices) & (bend_to_arch(vertices)[:, 2] < STOMION[2] + MOUTH_INTERIOR_DEPTH)


def region_of_vertices(vertices: np.ndarray, parts: HeadParts) -> np.ndarray:
    """(V,) uint8 :class:`Region` codes of design-frame vertices."""
    y, z = vertices[:, 1], vertices[:, 2]
    regions = np.full(len(vertices), Region.HEAD, dtype=np.uint8)
    neck = y < _neck_line(z)
    regions[(z > 0.005) & (y < 0.075) & ~neck] = Region.FACE
    regions[neck] = Region.NECK
    head = np.zeros(len(vertices), dtype=bool)
    head[parts.head] = True
    regions[head & _mouth_interior(vertices)] = Region.MOUTH
    regions[~head] = Region.EYE
    return regions


def jaw_side_of(vertices: np.ndarray) -> np.ndarray:
    """(V,) in [0, 1]: 1 on the lower-jaw side of the mouth, 0 on the upper side.

    Across the mouth slot the switch is sub-millimetre (the lips part cleanly); past the
    mouth corners it widens to about a centimetre and the boundary rises towards the jaw
    joint, so the cheeks stretch smoothly when the jaw opens.
    """
    bent = bend_to_arch(vertices)
    centre_y, _ = slot_centre_and_gap(bent[:, 0])
    past_corner = np.abs(bent[:, 0]) - (MOUTH_HALF_WIDTH - 0.004)
    boundary = centre_y + 0.024 * smoothstep(past_corner / 0.04)
    width = 0.0003 + 0.010 * smoothstep(past_corner / 0.022)
    return sigmoid((boundary - bent[:, 1]) / width)


