"""ICT-FaceKit Light as a FLAME-format :class:`~nphm_core.scans.morphable.MorphableModel`.

Two inputs give the same model:

* the compact npz (``ict_facekit_light.npz``: ``neutral``, ``triangles``,
  ``identity_deltas``, ``expression_deltas``, ``expression_names``, ``landmarks68``,
  ``region``), or
* a folder in the kit's own layout, as a user downloads it: ``FaceXModel/`` (or the
  folder itself) holding ``generic_neutral_mesh.obj``, ``identityNNN.obj``,
  ``<expressionName>.obj`` and ``vertex_indices.json``.

Only the first 14,062 vertices of the kit are kept (face, head and neck, mouth socket,
eye sockets); eyeballs, teeth, gums, lashes and the rest are dropped. The kit's quads are
split into the triangles (a, b, c), (a, c, d), as the npz did.

For the kit layout the 68 landmarks are ``idx_to_landmark_verts`` of
``vertex_indices.json`` (iBUG-68 order, the same ids the npz holds). That file has no
regions, so regions come from the vertex ranges of the kit README's topology table
(:data:`KIT_REGION_VERTEX_RANGES`), checked against the mesh because an older release of
the kit ordered the eye and mouth sockets differently.

Conversion to the FLAME frame: centimetres to metres, then a translation that puts the
vertex centroid of the face and head regions at the origin; the axes are FLAME's already.
Identity components keep the kit's N(0, 1) coefficient scale, expressions its [0, 1].

Joints and skinning follow FLAME's five joints, but ICT animates the jaw, the eyelids and
the gaze with blendshapes (``jawOpen``, ``eyeBlink_*``, ``eyeLook*``): the jaw and eye
joints carry no skinning weight and ``posedirs`` is zero, so a jaw or eye pose moves
nothing and only the global and neck rotations act on the mesh.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import re
import zipfile
from pathlib import Path

import numpy as np
import scipy.sparse
import trimesh

from nphm_core.scans.morphable import JOINT_NAMES, MorphableModel, Region

log = logging.getLogger(__name__)

KEPT_VERTEX_COUNT = 14062
"""Vertices 0..14061 of the kit: face, head and neck, mouth socket, eye sockets."""

CENTIMETRES_TO_METRES = 0.01


class IctRegion:
    """The kit's region codes, as stored in the npz ``region`` array."""

    FACE = 0
    HEAD_AND_NECK = 1
    MOUTH_SOCKET = 2
    LEFT_EYE_SOCKET = 3
    RIGHT_EYE_SOCKET = 4


KIT_REGION_VERTEX_RANGES = (
    (IctRegion.FACE, 0, 9409),
    (IctRegion.HEAD_AND_NECK, 9409, 11248),
    (IctRegion.MOUTH_SOCKET, 11248, 13294),
    (IctRegion.LEFT_EYE_SOCKET, 13294, 13678),
    (IctRegion.RIGHT_EYE_SOCKET, 13678, 14062),
)
"""(region, first vertex, end vertex) from the "Face Model Topology" table of the
ICT-FaceKit README (light model). "Left" is the subject's left, +x."""

NPZ_KEYS = (
    "neutral", "triangles", "identity_deltas", "expression_deltas",
    "expression_names", "landmarks68", "region",
)

KIT_SUBFOLDER = "FaceXModel"
KIT_NEUTRAL_MESH = "generic_neutral_mesh.obj"
KIT_CONFIG = "vertex_indices.json"
KIT_LANDMARKS_KEY = "idx_to_landmark_verts"
KIT_EXPRESSIONS_KEY = "expressions"
IDENTITY_FILE = re.compile(r"identity(\d+)\.obj")

LANDMARK_COUNT = 68
CHIN_LANDMARK = 8
JAW_HINGE_LANDMARKS = np.array([1, 2, 14, 15])
"""Jaw contour points just in front of the ears; their mean lies between the jaw hinges."""
LEFT_EYE_LANDMARKS = np.arange(42, 48)
"""iBUG 42-47 outline the subject's left eye (+x); 36-41 the right eye."""
RIGHT_EYE_LANDMARKS = np.arange(36, 42)

NECK_MARGIN_BELOW_CHIN_M = 0.02
"""Face and head vertices more than this below the chin landmark are labelled NECK."""

KINTREE_PARENTS = np.array([-1, 0, 1, 1, 1], dtype=np.int64)
POSE_FEATURE_COUNT = 9 * (len(JOINT_NAMES) - 1)


@dataclasses.dataclass(frozen=True)
class _KitArrays:
    """ICT-FaceKit data as the kit ships it: kit frame, centimetres.

    Attributes:
        neutral: (V, 3) float64 neutral mesh vertices, cm.
        triangles: (F, 3) int64 vertex ids.
        identity_deltas: (S, V, 3) float64 identity shape minus neutral, cm.
        expression_deltas: (E, V, 3) float64 expression shape minus neutral, cm.
        expression_names: E names.
        landmark_vertices: (68,) int64 vertex ids in iBUG-68 order.
        regions: (V,) uint8 :class:`IctRegion` codes.
    """

    neutral: np.ndarray
    triangles: np.ndarray
    identity_deltas: np.ndarray
    expression_deltas: np.ndarray
    expression_names: list[str]
    landmark_vertices: np.ndarray
    regions: np.ndarray


def load_ict_model(path: Path | str) -> MorphableModel:
    """Load ICT-FaceKit Light as a FLAME-format model (FLAME frame, metres).

    Args:
        path: the compact ``.npz`` file, or a folder in the kit's layout (the folder that
            holds ``FaceXModel/``, or the ``FaceXModel`` folder itself).

    Returns:
        A model with V = 14,062 vertices, S identity components (``num_shape``) then E
        expression components named after the kit's blendshapes, five FLAME joints, zero
        pose correctives, the 68 landmarks embedded on vertices, :class:`Region` codes
        and no vertex colours.

    Raises:
        FileNotFoundError: ``path`` or a file the kit layout needs does not exist.
        ValueError: a missing array or key, or arrays of the wrong shape.
    """
    path = Path(path)
    if path.is_dir():
        kit = _read_kit_folder(_kit_folder(path))
    elif path.is_file():
        kit = _read_npz(path)
    else:
        raise FileNotFoundError(f"{path}: ICT-FaceKit npz or folder not found")
    return _to_flame_model(kit)


def _read_npz(path: Path) -> _KitArrays:
    """Read and check the compact npz."""
    try:
        archive = np.load(path)
    except (OSError, ValueError, zipfile.BadZipFile) as error:
        raise ValueError(f"{path}: not a readable npz archive ({error})") from error
    with archive:
        missing = [key for key in NPZ_KEYS if key not in archive.files]
        if missing:
            raise ValueError(f"{path}: missing array '{missing[0]}' (needs {', '.join(NPZ_KEYS)})")
        try:
            kit = _KitArrays(
                neutral=archive["neutral"].astype(np.float64),
                triangles=archive["triangles"].astype(np.int64),
                identity_deltas=archive["identity_deltas"].astype(np.float64),
                expression_deltas=archive["expression_deltas"].astype(np.float64),
                expression_names=[str(name) for name in archive["expression_names"]],
                landmark_vertices=archive["landmarks68"].astype(np.int64),
                regions=archive["region"].astype(np.uint8),
            )
        except (ValueError, TypeError) as error:  # object arrays, non-numeric dtypes
            raise ValueError(f"{path}: unusable array ({error})") from error
    _check_shapes(path, kit)
    return kit


def _check_shapes(path: Path, kit: _KitArrays) -> None:
    """Raise ValueError naming ``path`` and the first array whose shape or values do not fit."""
    num_vertices = kit.neutral.shape[0]
    expected = {
        "neutral": (kit.neutral.shape, (num_vertices, 3)),
        "triangles": (kit.triangles.shape, (kit.triangles.shape[0], 3)),
        "identity_deltas": (kit.identity_deltas.shape[1:], (num_vertices, 3)),
        "expression_deltas": (kit.expression_deltas.shape[1:], (num_vertices, 3)),
        "expression_names": ((len(kit.expression_names),), (kit.expression_deltas.shape[0],)),
        "landmarks68": (kit.landmark_vertices.shape, (LANDMARK_COUNT,)),
        "region": (kit.regions.shape, (num_vertices,)),
    }
    for key, (shape, wanted) in expected.items():
        if tuple(shape) != tuple(wanted):
            raise ValueError(f"{path}: array '{key}' has shape {tuple(shape)}, expected {tuple(wanted)}")
    for key, ids in (("triangles", kit.triangles), ("landmarks68", kit.landmark_vertices)):
        if ids.size and (ids.min() < 0 or ids.max() >= num_vertices):
            raise ValueError(f"{path}: array '{key}' holds vertex ids outside 0..{num_vertices - 1}")


def _kit_folder(path: Path) -> Path:
    """The folder holding the kit's files: ``path/FaceXModel`` or ``path`` itself."""
    for folder in (path / KIT_SUBFOLDER, path):
        if (folder / KIT_NEUTRAL_MESH).is_file():
            return folder
    raise FileNotFoundError(f"{path}: no {KIT_NEUTRAL_MESH} in it or in its {KIT_SUBFOLDER}/ subfolder")


def _read_kit_folder(folder: Path) -> _KitArrays:
    """Read the kit's OBJ files and vertex_indices.json, keeping the first 14,062 vertices."""
    config = _read_kit_config(folder / KIT_CONFIG)
    neutral_path = folder / KIT_NEUTRAL_MESH
    neutral_lines = _obj_lines(neutral_path)
    neutral_all = _obj_vertices(neutral_path, neutral_lines)
    if neutral_all.shape[0] < KEPT_VERTEX_COUNT:
        raise ValueError(f"{neutral_path}: {neutral_all.shape[0]} vertices, expected at least {KEPT_VERTEX_COUNT}")
    triangles = _kept_triangles(neutral_path, _obj_polygons(neutral_path, neutral_lines))

    identity_paths = _identity_paths(folder)
    expression_paths = _expression_paths(folder, config[KIT_EXPRESSIONS_KEY])
    log.info("%s: %d identity and %d expression shapes", folder, len(identity_paths), len(expression_paths))

    landmarks = np.asarray(config[KIT_LANDMARKS_KEY], dtype=np.int64)
    if landmarks.shape != (LANDMARK_COUNT,) or landmarks.min() < 0 or landmarks.max() >= KEPT_VERTEX_COUNT:
        raise ValueError(
            f"{folder / KIT_CONFIG}: '{KIT_LANDMARKS_KEY}' must be {LANDMARK_COUNT} ids below {KEPT_VERTEX_COUNT}"
        )

    neutral = neutral_all[:KEPT_VERTEX_COUNT]
    regions = _kit_regions()
    _check_kit_regions(folder, neutral, triangles, regions)
    return _KitArrays(
        neutral=neutral,
        triangles=triangles,
        identity_deltas=_morph_deltas(identity_paths, neutral_all),
        expression_deltas=_morph_deltas(list(expression_paths.values()), neutral_all),
        expression_names=list(expression_paths),
        landmark_vertices=landmarks,
        regions=regions,
    )


def _read_kit_config(path: Path) -> dict:
    """vertex_indices.json, checked for the keys this loader reads."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: ICT-FaceKit file not found")
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from error
    for key in (KIT_EXPRESSIONS_KEY, KIT_LANDMARKS_KEY):
        if key not in config:
            raise ValueError(f"{path}: missing key '{key}'")
    return config


def _identity_paths(folder: Path) -> list[Path]:
    """identity000.obj, identity001.obj, ... in order; the numbering must have no gaps."""
    numbered = {}
    for path in folder.glob("identity*.obj"):
        match = IDENTITY_FILE.fullmatch(path.name)
        if match:
            numbered[int(match.group(1))] = path
    if not numbered:
        raise FileNotFoundError(f"{folder}: no identityNNN.obj files")
    if sorted(numbered) != list(range(len(numbered))):
        raise ValueError(f"{folder}: identity files are not numbered 000..{len(numbered) - 1:03d} without gaps")
    return [numbered[number] for number in range(len(numbered))]


def _expression_paths(folder: Path, listed_names: list[str]) -> dict[str, Path]:
    """Expression name -> OBJ path: the names listed in the config whose files exist, in
    the config's order, then every other OBJ (the kit ships a few unlisted ones, such as
    PupilDilate_L and cheekRaiser_L) in sorted order, as the compact npz has them."""
    others = {
        path.stem: path for path in folder.glob("*.obj")
        if path.name != KIT_NEUTRAL_MESH and not IDENTITY_FILE.fullmatch(path.name)
    }
    listed = {name: others.pop(name) for name in listed_names if name in others}
    absent = len(listed_names) - len(listed)
    if absent:
        log.info(
            "%s: %d of the %d expressions listed in %s have no OBJ file", folder, absent, len(listed_names), KIT_CONFIG
        )
    return listed | {name: others[name] for name in sorted(others)}


def _morph_deltas(paths: list[Path], neutral_all: np.ndarray) -> np.ndarray:
    """(K, 14062, 3) float64 morph target minus neutral, cm, for the kept vertices."""
    deltas = np.empty((len(paths), KEPT_VERTEX_COUNT, 3))
    for index, path in enumerate(paths):
        vertices = _obj_vertices(path, _obj_lines(path))
        if vertices.shape != neutral_all.shape:
            raise ValueError(
                f"{path}: {vertices.shape[0]} vertices, expected {neutral_all.shape[0]} like {KIT_NEUTRAL_MESH}"
            )
        deltas[index] = vertices[:KEPT_VERTEX_COUNT] - neutral_all[:KEPT_VERTEX_COUNT]
    return deltas


def _obj_lines(path: Path) -> list[str]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: ICT-FaceKit file not found")
    return path.read_text().splitlines()


def _obj_vertices(path: Path, lines: list[str]) -> np.ndarray:
    """(N, 3) float64 positions of the ``v`` lines, in file order (extra values ignored)."""
    try:
        vertices = np.array([line.split()[1:4] for line in lines if line.startswith("v ")], dtype=np.float64)
    except ValueError as error:
        raise ValueError(f"{path}: malformed 'v' line ({error})") from error
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"{path}: 'v' lines must hold three coordinates")
    return vertices


def _obj_polygons(path: Path, lines: list[str]) -> list[list[int]]:
    """0-based vertex ids of each ``f`` line; ``v/vt/vn`` tokens give their ``v``."""
    try:
        polygons = [
            [int(token.split("/")[0]) - 1 for token in line.split()[1:]] for line in lines if line.startswith("f ")
        ]
    except ValueError as error:
        raise ValueError(f"{path}: malformed 'f' line ({error})") from error
    if any(len(polygon) < 3 or min(polygon) < 0 for polygon in polygons):
        raise ValueError(f"{path}: 'f' lines need three or more positive vertex ids")
    return polygons


def _kept_triangles(path: Path, polygons: list[list[int]]) -> np.ndarray:
    """(F, 3) int64 fan triangles (a, b, c), (a, c, d), ... of the polygons whose vertices
    are all kept, in file order."""
    kept = [polygon for polygon in polygons if max(polygon) < KEPT_VERTEX_COUNT]
    if not kept:
        raise ValueError(f"{path}: no faces among the first {KEPT_VERTEX_COUNT} vertices")
    triangles = [(polygon[0], polygon[i], polygon[i + 1]) for polygon in kept for i in range(1, len(polygon) - 1)]
    return np.array(triangles, dtype=np.int64)


def _kit_regions() -> np.ndarray:
    """(14062,) uint8 :class:`IctRegion` codes from the README's vertex ranges."""
    regions = np.empty(KEPT_VERTEX_COUNT, dtype=np.uint8)
    for region, start, end in KIT_REGION_VERTEX_RANGES:
        regions[start:end] = region
    return regions


def _check_kit_regions(folder: Path, neutral: np.ndarray, triangles: np.ndarray, regions: np.ndarray) -> None:
    """Check that the documented ranges fit this mesh: the sockets and the head touch only
    the face, never each other, and the left eye socket lies at +x."""
    edge_regions = regions[triangles[:, [[0, 1], [1, 2], [2, 0]]]].reshape(-1, 2)
    crossing = edge_regions[:, 0] != edge_regions[:, 1]
    off_face = (edge_regions != IctRegion.FACE).all(axis=1)
    left_x = neutral[regions == IctRegion.LEFT_EYE_SOCKET, 0].mean()
    right_x = neutral[regions == IctRegion.RIGHT_EYE_SOCKET, 0].mean()
    if (crossing & off_face).any() or not left_x > 0 > right_x:
        raise ValueError(
            f"{folder}: the mesh does not match the ICT-FaceKit Light vertex ranges (another kit release?)"
        )


def _to_flame_model(kit: _KitArrays) -> MorphableModel:
    """Convert kit arrays (cm) to a FLAME-format model (metres, face+head centroid at 0)."""
    vertices_m = kit.neutral * CENTIMETRES_TO_METRES
    face_and_head = np.isin(kit.regions, (IctRegion.FACE, IctRegion.HEAD_AND_NECK))
    v_template = vertices_m - vertices_m[face_and_head].mean(axis=0)
    deltas_m = np.concatenate([kit.identity_deltas, kit.expression_deltas]) * CENTIMETRES_TO_METRES
    j_regressor = _joint_regressor(kit.triangles, kit.regions, kit.landmark_vertices)
    landmark_faces, landmark_bary = _vertex_embedding(kit.triangles, kit.landmark_vertices)
    shapedirs = np.ascontiguousarray(deltas_m.transpose(1, 2, 0))
    regions = _flame_regions(kit.regions, v_template, v_template[kit.landmark_vertices[CHIN_LANDMARK], 1])
    weights = _skinning_weights(v_template, np.asarray(j_regressor @ v_template))
    v_template, faces, shapedirs, weights, regions, j_regressor = _add_eyeballs(
        v_template, kit.triangles, shapedirs, weights, regions, j_regressor
    )
    return MorphableModel(
        v_template=v_template,
        faces=faces,
        shapedirs=shapedirs,
        num_shape=kit.identity_deltas.shape[0],
        posedirs=np.zeros((v_template.shape[0], 3, POSE_FEATURE_COUNT)),
        j_regressor=j_regressor,
        weights=weights,
        kintree_parents=KINTREE_PARENTS.copy(),
        landmark_faces=landmark_faces,
        landmark_bary=landmark_bary,
        expression_names=list(kit.expression_names),
        vertex_colors=None,
        vertex_regions=regions,
    )


EYEBALL_RADIUS_M = 0.0118
"""Adult eyeball radius; the kit's own eyeballs are not part of the light model."""


def _add_eyeballs(v_template, faces, shapedirs, weights, regions, j_regressor):
    """Append one sphere per eye at the eye joints, moving rigidly with the joint.

    Without them a scanner would look through the eye sockets into the head, and rays
    through detected eye corners would land centimetres behind the face. Each sphere's
    blendshape offsets are its eye joint's (the regressor applied to the deltas), so it
    stays in its socket for every identity and expression.
    """
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=EYEBALL_RADIUS_M)
    joints = np.asarray(j_regressor @ v_template)
    joint_deltas = np.einsum("jv,vck->jck", j_regressor.toarray(), shapedirs)
    new_vertices, new_faces, new_dirs, new_weights = [v_template], [faces], [shapedirs], [weights]
    offset = v_template.shape[0]
    for name in ("left_eye", "right_eye"):
        joint = JOINT_NAMES.index(name)
        count = len(sphere.vertices)
        new_vertices.append(np.asarray(sphere.vertices) + joints[joint])
        new_faces.append(np.asarray(sphere.faces, dtype=faces.dtype) + offset)
        new_dirs.append(np.broadcast_to(joint_deltas[joint], (count, *joint_deltas.shape[1:])))
        eye_weights = np.zeros((count, weights.shape[1]))
        eye_weights[:, joint] = 1.0
        new_weights.append(eye_weights)
        offset += count
    added = offset - v_template.shape[0]
    regions = np.concatenate([regions, np.full(added, Region.EYE, dtype=regions.dtype)])
    j_regressor = scipy.sparse.hstack([j_regressor, scipy.sparse.csr_matrix((j_regressor.shape[0], added))]).tocsr()
    return (
        np.concatenate(new_vertices),
        np.concatenate(new_faces),
        np.ascontiguousarray(np.concatenate(new_dirs)),
        np.concatenate(new_weights),
        regions,
        j_regressor,
    )


def _flame_regions(ict_regions: np.ndarray, v_template: np.ndarray, chin_height_m: float) -> np.ndarray:
    """(V,) uint8 :class:`Region` codes: face, head, mouth and eye sockets as the kit has
    them, except that face and head vertices well below the chin (the lower neck, whose
    front the kit counts as face) become NECK."""
    ict_to_flame = np.array([Region.FACE, Region.HEAD, Region.MOUTH, Region.EYE, Region.EYE], dtype=np.uint8)
    regions = ict_to_flame[ict_regions]
    lower_neck = np.isin(ict_regions, (IctRegion.FACE, IctRegion.HEAD_AND_NECK)) & (
        v_template[:, 1] < chin_height_m - NECK_MARGIN_BELOW_CHIN_M
    )
    regions[lower_neck] = Region.NECK
    return regions


def _joint_regressor(triangles: np.ndarray, regions: np.ndarray, landmarks: np.ndarray) -> scipy.sparse.csr_matrix:
    """(5, V) sparse regressor, each row a convex average of a few vertices.

    global: centre of the open neck cut; jaw: between the jaw hinges (contour landmarks in
    front of the ears); neck: halfway between the two, inside the neck at about chin
    height; eyes: halfway between the eye socket's centroid (behind the eyeball centre)
    and the eyelid landmarks (in front of it), which lands within ~2 mm of the centroid of
    the kit's dropped eyeball on the neutral mesh.
    """
    num_vertices = regions.shape[0]
    global_row = _mean_row(_neck_cut_vertices(triangles, regions), num_vertices)
    jaw_row = _mean_row(landmarks[JAW_HINGE_LANDMARKS], num_vertices)
    rows = {
        "global": global_row,
        "neck": 0.5 * (global_row + jaw_row),
        "jaw": jaw_row,
        "left_eye": _eye_row(regions, landmarks, IctRegion.LEFT_EYE_SOCKET, LEFT_EYE_LANDMARKS),
        "right_eye": _eye_row(regions, landmarks, IctRegion.RIGHT_EYE_SOCKET, RIGHT_EYE_LANDMARKS),
    }
    return scipy.sparse.csr_matrix(np.stack([rows[name] for name in JOINT_NAMES]))


def _mean_row(vertex_ids: np.ndarray, num_vertices: int) -> np.ndarray:
    """(V,) weights averaging ``vertex_ids`` equally."""
    row = np.zeros(num_vertices)
    np.add.at(row, vertex_ids, 1.0 / len(vertex_ids))
    return row


def _eye_row(regions: np.ndarray, landmarks: np.ndarray, socket: int, eye_landmarks: np.ndarray) -> np.ndarray:
    socket_row = _mean_row(np.flatnonzero(regions == socket), regions.shape[0])
    return 0.5 * (socket_row + _mean_row(landmarks[eye_landmarks], regions.shape[0]))


def _neck_cut_vertices(triangles: np.ndarray, regions: np.ndarray) -> np.ndarray:
    """Ids of the head-and-neck vertices on the mesh's open boundary (the neck cut)."""
    edges = np.sort(triangles[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    unique_edges, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = np.unique(unique_edges[counts == 1])
    cut = boundary[regions[boundary] == IctRegion.HEAD_AND_NECK]
    if cut.size == 0:
        raise ValueError("ICT mesh has no open boundary in the head and neck region (no neck cut)")
    return cut


def _skinning_weights(v_template: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """(V, 5) weights: all on the neck joint above its height, blending smoothly
    (smoothstep in y) to all on the global joint at the height of the neck cut's centre."""
    global_index, neck_index = JOINT_NAMES.index("global"), JOINT_NAMES.index("neck")
    neck_height, cut_height = joints[neck_index, 1], joints[global_index, 1]
    depth = np.clip((neck_height - v_template[:, 1]) / (neck_height - cut_height), 0.0, 1.0)
    on_global = depth * depth * (3.0 - 2.0 * depth)
    weights = np.zeros((v_template.shape[0], len(JOINT_NAMES)))
    weights[:, global_index] = on_global
    weights[:, neck_index] = 1.0 - on_global
    return weights


def _vertex_embedding(triangles: np.ndarray, vertex_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Embed vertices as barycentric points: for each, the first triangle that uses it and
    weight 1 on its corner. Returns (L,) int64 face ids and (L, 3) float64 coordinates."""
    uses = (triangles[None] == vertex_ids[:, None, None]).reshape(len(vertex_ids), -1)
    unused = ~uses.any(axis=1)
    if unused.any():
        raise ValueError(f"ICT landmark vertices {vertex_ids[unused].tolist()} belong to no triangle")
    first_use = uses.argmax(axis=1)
    return (first_use // 3).astype(np.int64), np.eye(3)[first_use % 3]
