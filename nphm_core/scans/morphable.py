"""A morphable head model in FLAME's file format, and its linear blend skinning in numpy.

Frame and units: the FLAME frame, metres, +y up, +z out of the face, +x towards the
subject's left, vertex centroid near the origin. The NPHM canonical frame is this frame
scaled by :data:`NPHM_UNITS_PER_METRE`.

The pickle keys are FLAME's own (``v_template``, ``f``, ``shapedirs``, ``posedirs``,
``J_regressor``, ``weights``, ``kintree_table``, ``J``) plus a ``landmark_embedding``
dict in the layout of FLAME's ``landmark_embedding.npy`` and a few extra keys that FLAME
loaders ignore (component counts and names, albedo, vertex regions). :func:`load_model`
also reads FLAME's own 2020 and 2023 pickles (see :mod:`nphm_core.scans.flame_pickle`).
"""
from __future__ import annotations

import dataclasses
import functools
import pickle
from pathlib import Path

import numpy as np
import scipy.sparse
from scipy.spatial.transform import Rotation

from nphm_core.pipeline.atomic import atomic_path
from nphm_core.pipeline.layout import Layout
from nphm_core.scans.flame_pickle import (
    FLAME_EXPRESSION_COMPONENTS,
    check_flame_arrays,
    embedded_landmarks,
    read_flame_pickle,
    read_landmark_embedding,
)

JOINT_NAMES = ("global", "neck", "jaw", "left_eye", "right_eye")
"""FLAME's five joints; a pose is 15 axis-angle values in this order."""

IBUG68_CONTOUR = np.arange(0, 17)
"""iBUG-68 ids of the jaw contour (0-16); the other 51 are the inner landmarks."""

IBUG68_INNER = np.arange(17, 68)

LANDMARKS_USED = np.arange(17, 65)
"""The 48 iBUG points used for alignment, as in the paper: ids 17-64 (brows, nose, eyes,
outer lips, upper inner lip). The jaw contour (0-16) slides with head pose and the lower
inner lip (65-67) with the jaw, so neither constrains the rigid pose."""


class Region:
    """Vertex region codes stored in ``vertex_regions``."""

    FACE = 0
    HEAD = 1
    MOUTH = 2
    EYE = 3
    NECK = 4


_FLAME_ROOT_PARENT = np.iinfo(np.uint32).max


@dataclasses.dataclass
class MorphableModel:
    """A FLAME-format morphable model; every array is in the FLAME frame, metres.

    Attributes:
        v_template: (V, 3) float64 mean head.
        faces: (F, 3) int64 triangles.
        shapedirs: (V, 3, S + E) float64, identity components then expression components;
            coefficients are on an N(0, 1) scale for identity, [0, 1] for expression.
        num_shape: S, the number of identity components.
        posedirs: (V, 3, 36) float64 pose correctives on concat_{j=1..4}(R_j - I).
        j_regressor: (J, V) sparse joint regressor (J = 5).
        weights: (V, J) float64 skinning weights, rows sum to one.
        kintree_parents: (J,) int64 parent joint ids, -1 for the root.
        landmark_faces: (68, ) int64 face ids of the iBUG-68 landmark embedding.
        landmark_bary: (68, 3) float64 barycentric coordinates in those faces.
        expression_names: E names of the expression components.
        vertex_colors: (V, 3) uint8 albedo, or None.
        vertex_regions: (V,) uint8 :class:`Region` codes, or None.
    """

    v_template: np.ndarray
    faces: np.ndarray
    shapedirs: np.ndarray
    num_shape: int
    posedirs: np.ndarray
    j_regressor: scipy.sparse.csr_matrix
    weights: np.ndarray
    kintree_parents: np.ndarray
    landmark_faces: np.ndarray
    landmark_bary: np.ndarray
    expression_names: list[str]
    vertex_colors: np.ndarray | None = None
    vertex_regions: np.ndarray | None = None

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def num_expression(self) -> int:
        return int(self.shapedirs.shape[2] - self.num_shape)

    def expression_index(self, name: str) -> int:
        """Index of the expression component ``name`` within the expression block."""
        return self.expression_names.index(name)

    def shaped_vertices(self, shape: np.ndarray | None = None, expression: np.ndarray | None = None) -> np.ndarray:
        """(V, 3) template plus identity and expression blendshapes (no pose)."""
        coeffs = np.zeros(self.shapedirs.shape[2])
        if shape is not None:
            coeffs[: len(shape)] = shape
        if expression is not None:
            coeffs[self.num_shape : self.num_shape + len(expression)] = expression
        return self.v_template + np.einsum("vck,k->vc", self.shapedirs, coeffs)

    def vertices(
        self,
        shape: np.ndarray | None = None,
        expression: np.ndarray | None = None,
        pose: np.ndarray | None = None,
    ) -> np.ndarray:
        """(V, 3) posed vertices by FLAME's LBS; ``pose`` is (15,) axis-angle (global first)."""
        v_shaped = self.shaped_vertices(shape, expression)
        if pose is None:
            return v_shaped
        return linear_blend_skinning(
            v_shaped, np.asarray(pose, dtype=np.float64).reshape(-1, 3), self.posedirs,
            self.j_regressor, self.weights, self.kintree_parents,
        )

    def landmarks(self, vertices: np.ndarray) -> np.ndarray:
        """(68, 3) iBUG-68 landmarks of a mesh with this model's topology."""
        if len(self.landmark_faces) == 0:
            raise ValueError("this model has no landmark embedding (FLAME's pickles need landmark_embedding.npy)")
        return barycentric_points(vertices, self.faces, self.landmark_faces, self.landmark_bary)

    def flame_arrays(self, shapedirs: np.ndarray | None = None) -> dict:
        """The arrays of a FLAME model file, named and typed as FLAME 2020/2023 have them.

        Args:
            shapedirs: (V, 3, K) the blendshapes to store, in the layout the file is for
                (default: this model's own, identity then expression columns).
        """
        parents = self.kintree_parents.astype(np.int64)
        return {
            "v_template": self.v_template,
            "f": self.faces.astype(np.uint32),
            "shapedirs": self.shapedirs if shapedirs is None else shapedirs,
            "posedirs": self.posedirs,
            "J_regressor": scipy.sparse.csc_matrix(self.j_regressor),
            "weights": self.weights,
            "kintree_table": np.stack([np.where(parents < 0, _FLAME_ROOT_PARENT, parents), np.arange(len(parents))]).astype(np.int64),
            "J": self.j_regressor @ self.v_template,
            "bs_style": "lbs",
            "bs_type": "lrotmin",
        }

    def save(self, path: Path | str) -> None:
        """Write a FLAME-format pickle (atomically), with this project's extras."""
        contour_faces = self.landmark_faces[IBUG68_CONTOUR]
        payload = {
            **self.flame_arrays(),
            "landmark_embedding": {
                "full_lmk_faces_idx": self.landmark_faces.astype(np.int64)[None],
                "full_lmk_bary_coords": self.landmark_bary[None],
                "static_lmk_faces_idx": self.landmark_faces[IBUG68_INNER].astype(np.int64),
                "static_lmk_bary_coords": self.landmark_bary[IBUG68_INNER],
                "contour_lmk_faces_idx": contour_faces.astype(np.int64),
            },
            "num_shape_components": self.num_shape,
            "expression_names": list(self.expression_names),
            "vertex_colors": self.vertex_colors,
            "vertex_regions": self.vertex_regions,
        }
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as handle:
                pickle.dump(payload, handle, protocol=4)


def load_model(path: Path | str, landmark_embedding: Path | str | None = None) -> MorphableModel:
    """Read a FLAME-format pickle: FLAME 2020 (chumpy arrays, without chumpy), FLAME 2023, or
    one written by :meth:`MorphableModel.save`.

    Args:
        path: the pickle.
        landmark_embedding: FLAME's ``landmark_embedding.npy`` for FLAME's own pickles,
            which carry none; this project's pickles embed theirs.

    Raises:
        ValueError: unreadable file, a missing key or a wrongly shaped array (named).
    """
    data = read_flame_pickle(path)
    check_flame_arrays(path, data)
    shapedirs = np.asarray(data["shapedirs"], dtype=np.float64)
    if "num_shape_components" in data:
        num_shape = int(data["num_shape_components"])
    else:  # FLAME's files: identity components first, the last 100 are expressions
        num_shape = shapedirs.shape[2] - FLAME_EXPRESSION_COMPONENTS
        if num_shape < 0:
            raise ValueError(
                f"{path}: key 'shapedirs' has {shapedirs.shape[2]} shapedirs components and no "
                f"'num_shape_components'; FLAME's files end in {FLAME_EXPRESSION_COMPONENTS} expression components"
            )
    if landmark_embedding is not None:
        landmark_faces, landmark_bary = read_landmark_embedding(landmark_embedding)
    else:
        embedded = embedded_landmarks(path, data)
        landmark_faces, landmark_bary = embedded if embedded is not None else (np.zeros(0, np.int64), np.zeros((0, 3)))
    parents = np.asarray(data["kintree_table"][0], dtype=np.int64)
    parents[0] = -1
    num_expression = shapedirs.shape[2] - num_shape
    return MorphableModel(
        v_template=np.asarray(data["v_template"], dtype=np.float64),
        faces=np.asarray(data["f"], dtype=np.int64),
        shapedirs=shapedirs,
        num_shape=num_shape,
        posedirs=np.asarray(data["posedirs"], dtype=np.float64),
        j_regressor=scipy.sparse.csr_matrix(data["J_regressor"]),
        weights=np.asarray(data["weights"], dtype=np.float64),
        kintree_parents=parents,
        landmark_faces=landmark_faces,
        landmark_bary=landmark_bary,
        expression_names=list(data.get("expression_names", [f"expression_{i:03d}" for i in range(num_expression)])),
        vertex_colors=data.get("vertex_colors"),
        vertex_regions=data.get("vertex_regions"),
    )


@functools.lru_cache(maxsize=4)
def _load_model_cached(path: str, mtime: float) -> MorphableModel:
    return load_model(path)


def load_model_cached(path: Path | str) -> MorphableModel:
    """:func:`load_model`, read once per process for as long as the file is unchanged.

    Per-scan workers call this for every scan; the pickle is read on the first call only.
    """
    path = Path(path)
    return _load_model_cached(str(path), path.stat().st_mtime)


def barycentric_points(vertices: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(N, 3) points sum_i bary[n, i] * vertices[faces[face_ids[n], i]]."""
    return np.einsum("nij,ni->nj", vertices[faces[face_ids]], bary)


def linear_blend_skinning(
    v_shaped: np.ndarray,
    pose: np.ndarray,
    posedirs: np.ndarray,
    j_regressor: scipy.sparse.spmatrix,
    weights: np.ndarray,
    parents: np.ndarray,
) -> np.ndarray:
    """FLAME's LBS for one mesh.

    Args:
        v_shaped: (V, 3) vertices after identity/expression blendshapes.
        pose: (J, 3) axis-angle per joint, root first.
        posedirs: (V, 3, 9 (J - 1)) pose correctives.
        j_regressor: (J, V) sparse.
        weights: (V, J) skinning weights.
        parents: (J,) parent ids, -1 for the root; parents precede children.

    Returns:
        (V, 3) posed vertices.
    """
    joints = np.asarray(j_regressor @ v_shaped)
    rotations = Rotation.from_rotvec(pose).as_matrix()
    pose_feature = (rotations[1:] - np.eye(3)).reshape(-1)
    v_posed = v_shaped + np.einsum("vcp,p->vc", posedirs, pose_feature)

    num_joints = len(parents)
    world = np.zeros((num_joints, 4, 4))
    for joint in range(num_joints):
        local = np.eye(4)
        local[:3, :3] = rotations[joint]
        parent = parents[joint]
        local[:3, 3] = joints[joint] - (joints[parent] if parent >= 0 else 0.0)
        world[joint] = local if parent < 0 else world[parent] @ local
    relative = world.copy()
    relative[:, :3, 3] -= np.einsum("jab,jb->ja", world[:, :3, :3], joints)

    blended = np.einsum("vj,jab->vab", weights, relative)
    return np.einsum("vab,vb->va", blended[:, :3, :3], v_posed) + blended[:, :3, 3]


def template_model(layout: Layout) -> MorphableModel:
    """The template model ``acquire`` wrote (read once per process)."""
    return load_model_cached(layout.template_model())
