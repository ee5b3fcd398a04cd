"""A simulated structured-light head scanner driven by a morphable model.

From model coefficients it produces what a real rig would: a remeshed surface (topology
unlike the model's) at a chosen density, fine skin detail the model cannot express, a
hair volume over the scalp, sensor noise, holes where no camera sees and random dropouts,
vertex colours, in millimetres and in a random pose. The truth it returns (coefficients,
transform, landmarks, and each model vertex's true position on the scan) is stored apart
from the scan and read only by metrics.

Frames: the model works in the FLAME frame (metres); the scan is in the scanner frame
(mm): ``x_scan = 1000 R x_flame + t``. The canonical NPHM frame is ``4 x_flame``, so the
true raw -> canonical similarity is ``s = 0.004, R_c = R^T, t_c = -s R^T t``.
"""
from __future__ import annotations

import dataclasses
import logging

import fast_simplification
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from nphm_core.geometry.noise import fourier_noise
from nphm_core.geometry.normals import vertex_normals
from nphm_core.geometry.raycast import MeshRaycaster, visible_vertices
from nphm_core.geometry.subdivide import midpoint_subdivide
from nphm_core.geometry.units import MM_PER_METRE, NPHM_UNITS_PER_METRE
from nphm_core.scans.morphable import MorphableModel, Region
from nphm_core.scans.scan_io import Scan
from nphm_core.sources.config import ScannerParams

logger = logging.getLogger(__name__)

HAIR_VISIBLE_MM = 0.25
"""A model vertex counts as under hair (truth ``hair_mask``) where the hair lifts the
surface by more than this: the soft hairline has thin hair well before hair_amount 0.5."""

REMESH_MARGIN = 1.2
"""Decimation keeps relatively more vertices where the surface curves (hair, ears), which
the cameras see less of: the kept vertex count measured ~0.84 of the area-based estimate."""


@dataclasses.dataclass(frozen=True)
class SubjectStyle:
    """What stays fixed across one subject's scans: skin, hair and the detail pattern."""

    skin_gain: np.ndarray  # (3,) multiplies the albedo
    hair_color: np.ndarray  # (3,) RGB 0-255
    hairline_m: float  # front hairline height above the brows, metres
    detail_seed: int

    @classmethod
    def random(cls, rng: np.random.Generator) -> SubjectStyle:
        brightness = rng.uniform(0.7, 1.08)
        skin_gain = brightness * np.array([1.0, rng.uniform(0.92, 1.02), rng.uniform(0.88, 1.04)])
        hair = rng.choice([[40, 28, 20], [85, 60, 38], [20, 18, 18], [150, 110, 70], [110, 105, 100]])
        return cls(skin_gain, np.asarray(hair, dtype=float) * rng.uniform(0.8, 1.2), rng.uniform(0.045, 0.07), int(rng.integers(2**31)))


@dataclasses.dataclass
class ScanTruth:
    """Ground truth of one simulated scan (raw frame, mm, unless stated)."""

    shape: np.ndarray  # (S,) identity coefficients
    expression: np.ndarray  # (E,) expression coefficients
    pose: np.ndarray  # (15,) FLAME pose
    scale: float  # raw -> canonical similarity: x_c = s R x + t
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,) canonical units
    landmarks: np.ndarray  # (68, 3) iBUG-68 on the scan, raw frame, mm
    vertex_positions: np.ndarray  # (V, 3) each model vertex's true position on the scan surface
    hair_mask: np.ndarray  # (V,) bool, model vertices under visible hair (> HAIR_VISIBLE_MM)

    def arrays(self) -> dict[str, np.ndarray]:
        return {field.name: np.asarray(getattr(self, field.name)) for field in dataclasses.fields(self)}


def random_pose(params: ScannerParams, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(3, 3) rotation (yaw about y, pitch about x, roll about z) and (3,) translation, mm."""
    yaw, pitch, roll = (rng.uniform(-limit, limit) for limit in (params.yaw_deg, params.pitch_deg, params.roll_deg))
    rotation = Rotation.from_euler("zyx", [roll, yaw, pitch], degrees=True).as_matrix()
    return rotation, rng.uniform(-params.translation_mm, params.translation_mm, 3)


def hair_amount(template: np.ndarray, landmarks: np.ndarray, regions: np.ndarray | None, hairline_m: float) -> np.ndarray:
    """(V,) in [0, 1]: how much each vertex is covered by hair (FLAME frame, metres).

    The hairline runs from ``hairline_m`` above the brows at the front down to below the
    ears at the back of the head.
    """
    brow_y = landmarks[17:27, 1].mean()
    front_z = landmarks[17:27, 2].mean() - 0.01
    back_z = template[:, 2].min()
    nape_y = landmarks[48:55, 1].mean() - 0.005
    backwards = np.clip((front_z - template[:, 2]) / (front_z - back_z), 0.0, 1.0)
    blend = backwards**2 * (3.0 - 2.0 * backwards)  # smoothstep
    hairline = (brow_y + hairline_m) * (1.0 - blend) + nape_y * blend
    amount = 1.0 / (1.0 + np.exp(-(template[:, 1] - hairline) / 0.004))
    if regions is not None:
        amount[np.isin(regions, [Region.MOUTH, Region.EYE, Region.NECK])] = 0.0
    return amount


def simulate_scan(
    model: MorphableModel,
    albedo: np.ndarray,
    shape: np.ndarray,
    expression: np.ndarray,
    pose: np.ndarray,
    style: SubjectStyle,
    params: ScannerParams,
    rng: np.random.Generator,
) -> tuple[Scan, ScanTruth]:
    """Scan one head.

    Args:
        model: the generating model.
        albedo: (V, 3) uint8 per model vertex.
        shape, expression, pose: model coefficients (see :meth:`MorphableModel.vertices`).
        style: the subject's skin, hair and detail.
        params: scanner settings.
        rng: randomness of this scan (pose, noise, holes).

    Returns:
        The raw scan (mm, scanner frame, vertex colours) and its truth.
    """
    posed = model.vertices(shape, expression, pose)
    rest = model.shaped_vertices(shape)
    template_landmarks = model.landmarks(rest)
    hair = hair_amount(rest, template_landmarks, model.vertex_regions, style.hairline_m) if params.hair else np.zeros(len(rest))
    colour = albedo * style.skin_gain[None]
    colour = colour * (1.0 - hair[:, None]) + style.hair_color[None] * hair[:, None]

    rotation, translation = random_pose(params, rng)
    to_raw = lambda points: MM_PER_METRE * points @ rotation.T + translation  # noqa: E731 - tiny local transform

    # Remesh to more than the target so that what the cameras see ends near it.
    visible = _visible_fraction(to_raw(posed), model.faces, params)
    target_vertices = int(REMESH_MARGIN * params.vertices / max(visible, 0.2))
    faces, fine = _subdivide_to(model.faces, np.column_stack([posed, rest, colour, hair]), 2 * target_vertices)
    fine_posed, fine_rest, fine_colour, fine_hair = fine[:, :3], fine[:, 3:6], fine[:, 6:9], fine[:, 9]
    normals = vertex_normals(fine_posed, faces)

    detail_rng = np.random.default_rng(style.detail_seed)
    detail = params.detail_mm / MM_PER_METRE * fourier_noise(fine_rest, (0.012, 0.006, 0.003), detail_rng)
    skin = fine_posed + normals * detail[:, None]
    strands = 1.0 + 0.35 * fourier_noise(fine_rest, (0.03, 0.008), detail_rng)
    hair_offset = params.hair_thickness_mm / MM_PER_METRE * fine_hair * np.clip(strands, 0.2, None)
    surface = skin + normals * hair_offset[:, None]
    strand_shade = np.clip(1.0 + 0.25 * fine_hair * fourier_noise(fine_rest, (0.004, 0.0015), detail_rng), 0.5, 1.5)
    fine_colour = fine_colour * strand_shade[:, None]

    vertices, scan_faces = _remesh(surface, faces, target_vertices)
    colours = fine_colour[cKDTree(surface).query(vertices, workers=-1)[1]]
    vertices = to_raw(vertices)
    scan_normals = vertex_normals(vertices, scan_faces)
    vertices = vertices + scan_normals * rng.normal(0.0, params.noise_mm, (len(vertices), 1))
    vertices, scan_faces, colours = _cut_unseen(vertices, scan_faces, colours, scan_normals, params, rng)

    scale = NPHM_UNITS_PER_METRE / MM_PER_METRE
    truth = ScanTruth(
        shape=np.asarray(shape, dtype=np.float64),
        expression=np.asarray(expression, dtype=np.float64),
        pose=np.asarray(pose, dtype=np.float64),
        scale=scale,
        rotation=rotation.T,
        translation=-scale * rotation.T @ translation,
        landmarks=to_raw(model.landmarks(posed)),
        vertex_positions=to_raw(skin[: model.num_vertices]),
        hair_mask=hair * params.hair_thickness_mm > HAIR_VISIBLE_MM,
    )
    scan = Scan(vertices=vertices, faces=scan_faces, vertex_colors=np.clip(colours, 0, 255).astype(np.uint8))
    return scan, truth


def _subdivide_to(faces: np.ndarray, attributes: np.ndarray, min_faces: int) -> tuple[np.ndarray, np.ndarray]:
    while len(faces) < min_faces:
        faces, attributes = midpoint_subdivide(faces, attributes)
    return faces, attributes


def _remesh(vertices: np.ndarray, faces: np.ndarray, target_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation to about ``target_vertices``: a topology unlike the model's."""
    reduction = 1.0 - min(1.0, 2.0 * target_vertices / len(faces))
    points, new_faces = fast_simplification.simplify(vertices.astype(np.float32), faces.astype(np.int32), reduction)
    return points.astype(np.float64), new_faces.astype(np.int64)


def _scanner_cameras(vertices: np.ndarray, params: ScannerParams) -> np.ndarray:
    """(C, 3) camera centres on an arc in front of the head (raw frame, mm), alternately
    above and below eye level, 0.7 m from the head centre."""
    centre = vertices.mean(axis=0)
    yaws = np.deg2rad(np.linspace(-100.0, 100.0, params.cameras)) if params.cameras > 1 else np.zeros(1)
    elevations = np.deg2rad(np.where(np.arange(len(yaws)) % 2 == 0, 30.0, -10.0))
    directions = np.column_stack([np.sin(yaws) * np.cos(elevations), np.sin(elevations), np.cos(yaws) * np.cos(elevations)])
    return centre + 700.0 * directions


def _visible_fraction(vertices: np.ndarray, faces: np.ndarray, params: ScannerParams) -> float:
    """Share of the surface area the cameras see, estimated on the coarse model mesh (mm)."""
    normals = vertex_normals(vertices, faces)
    seen = visible_vertices(MeshRaycaster(vertices, faces), vertices, normals, _scanner_cameras(vertices, params), 82.0, 0.5)
    area = np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1)
    return float(area[seen[faces].all(axis=1)].sum() / area.sum())


def _cut_unseen(
    vertices: np.ndarray,
    faces: np.ndarray,
    colours: np.ndarray,
    normals: np.ndarray,
    params: ScannerParams,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Remove surface no scanner camera sees, random dropout holes, and small islands (mm)."""
    cameras = _scanner_cameras(vertices, params)
    seen = visible_vertices(MeshRaycaster(vertices, faces), vertices, normals, cameras, 82.0, tolerance=0.5)

    if params.holes and params.hole_radius_mm > 0:
        front = np.flatnonzero(seen & (normals[:, 2] > 0.2))
        if front.size:
            seeds = vertices[rng.choice(front, size=min(params.holes, front.size), replace=False)]
            near = cKDTree(seeds).query(vertices, distance_upper_bound=params.hole_radius_mm)[0]
            seen &= ~np.isfinite(near)

    kept = faces[seen[faces].all(axis=1)]
    kept = _drop_small_islands(kept, len(vertices), min_fraction=0.001)
    used = np.unique(kept)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[kept], colours[used]


def _drop_small_islands(faces: np.ndarray, num_vertices: int, min_fraction: float) -> np.ndarray:
    """Faces of the connected pieces holding at least ``min_fraction`` of the largest one's faces."""
    if len(faces) == 0:
        return faces
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    graph = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(num_vertices, num_vertices))
    _, label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    face_label = label[faces[:, 0]]
    sizes = np.bincount(face_label)
    return faces[sizes[face_label] >= min_fraction * sizes.max()]
