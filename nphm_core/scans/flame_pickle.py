"""Read FLAME-format pickles without chumpy: FLAME 2020 and 2023 files and this project's own.

FLAME 2020's ``generic_model.pkl`` was written with Python 2 and stores ``shapedirs`` (and
sometimes other arrays) as chumpy objects. Unpickling maps every ``chumpy`` class to a stub
that keeps the pickled state, whose ``x`` entry is the plain array, so chumpy is never
imported. FLAME 2023 files hold plain arrays. Landmark embeddings come with this
project's files, or from FLAME's separate ``landmark_embedding.npy``.

These files come from elsewhere, and a pickle can name any function to call while it
loads. Both readers resolve only the names an array, a sparse matrix or a chumpy value
needs (:data:`ALLOWED_GLOBALS`); any other name refuses the file, before anything runs.
"""
from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse

from nphm_core.pipeline.errors import one_line

FLAME_EXPRESSION_COMPONENTS = 100
"""FLAME 2020/2023 shapedirs: 300 identity then 100 expression components."""

REQUIRED_KEYS = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table")


class ChumpyStub:
    """Stands in for any chumpy class while unpickling; ``array`` is its value."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state

    @property
    def array(self) -> np.ndarray:
        state = self.state
        if isinstance(state, dict) and "x" in state:
            return np.asarray(_plain(state["x"]))
        raise ValueError("a chumpy object without an 'x' array")


ALLOWED_GLOBALS = frozenset(
    {
        *((numpy, name) for numpy in ("numpy.core.multiarray", "numpy._core.multiarray") for name in ("_reconstruct", "scalar")),
        *((numeric, "_frombuffer") for numeric in ("numpy.core.numeric", "numpy._core.numeric")),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("copyreg", "_reconstructor"),
        ("_codecs", "encode"),
        ("builtins", "object"),
        ("collections", "OrderedDict"),
    }
)
"""The globals a FLAME pickle may name: numpy's array and scalar reconstructors, the
plain-object reconstructor that scipy's sparse matrices and chumpy values are pickled
with, and the text-to-bytes call by which protocol 2 writes an array's bytes (their own classes are resolved apart: :data:`SPARSE_CLASSES`, chumpy's to
:class:`ChumpyStub`)."""

SPARSE_CLASSES = frozenset({"csc_matrix", "csr_matrix", "coo_matrix"})
"""The scipy.sparse classes a FLAME pickle may hold (``J_regressor``), from any of the
module paths scipy has kept them under (``scipy.sparse.csc``, ``scipy.sparse._csc``)."""


class _SafeUnpickler(pickle.Unpickler):
    """Resolves :data:`ALLOWED_GLOBALS`, :data:`SPARSE_CLASSES` and chumpy's classes (to
    the stub); refuses every other name, so no pickled call outside them runs."""

    def find_class(self, module: str, name: str) -> Any:
        if module == "chumpy" or module.startswith("chumpy."):
            return ChumpyStub
        sparse = (module == "scipy.sparse" or module.startswith("scipy.sparse.")) and name in SPARSE_CLASSES
        if sparse or (module, name) in ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refused to load {module}.{name}: not an array, sparse matrix or chumpy value")


def _plain(value: Any) -> Any:
    return value.array if isinstance(value, ChumpyStub) else value


def read_flame_pickle(path: Path | str) -> dict[str, Any]:
    """The pickle's dict with chumpy objects replaced by numpy arrays.

    Raises:
        ValueError: unreadable file, or not a dict (one line naming the file).
    """
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            data = _SafeUnpickler(handle, encoding="latin1").load()
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ModuleNotFoundError, ValueError) as error:
        raise ValueError(f"{path}: cannot read FLAME pickle ({type(error).__name__}: {one_line(error)})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a dict of arrays, got {type(data).__name__}")
    return {key: _plain(value) for key, value in data.items()}


def check_flame_arrays(path: Path | str, data: dict[str, Any]) -> None:
    """Raise ValueError naming the first missing key or wrongly shaped array."""
    for key in REQUIRED_KEYS:
        if key not in data:
            raise ValueError(f"{path}: FLAME pickle has no key '{key}'")
    vertices = np.shape(data["v_template"])
    if len(vertices) != 2 or vertices[1] != 3:
        raise ValueError(f"{path}: key 'v_template' has shape {vertices}, expected (V, 3)")
    num_vertices = vertices[0]
    num_joints = np.shape(data["kintree_table"])[1] if np.ndim(data["kintree_table"]) == 2 else -1
    expected = {
        "f": (None, 3),
        "shapedirs": (num_vertices, 3, None),
        "posedirs": (num_vertices, 3, 9 * (num_joints - 1)),
        "J_regressor": (num_joints, num_vertices),
        "weights": (num_vertices, num_joints),
        "kintree_table": (2, num_joints),
    }
    for key, shape in expected.items():
        actual = data[key].shape if scipy.sparse.issparse(data[key]) else np.shape(data[key])
        if len(actual) != len(shape) or any(want is not None and want != got for want, got in zip(shape, actual)):
            wanted = "(" + ", ".join("*" if want is None else str(want) for want in shape) + ")"
            raise ValueError(f"{path}: key '{key}' has shape {tuple(actual)}, expected {wanted}")


def read_landmark_embedding(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """(68,) face ids and (68, 3) barycentric weights from FLAME's ``landmark_embedding.npy``
    (a dict saved as a 0-d object array, read through the same allow-list as the pickles).

    Raises:
        ValueError: unreadable or refused file, or not an embedding (one line naming the file).
    """
    try:
        with open(path, "rb") as handle:
            version = np.lib.format.read_magic(handle)
            header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            _, _, dtype = header(handle)
            if not dtype.hasobject:
                raise ValueError(f"an array of {dtype}, not a dict")
            embedding = _SafeUnpickler(handle, encoding="latin1").load()
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ModuleNotFoundError, ValueError) as error:
        raise ValueError(f"{path}: cannot read landmark embedding ({type(error).__name__}: {one_line(error)})") from None
    embedding = embedding.item() if isinstance(embedding, np.ndarray) and embedding.shape == () else embedding
    if not isinstance(embedding, dict):
        raise ValueError(f"{path}: expected a landmark embedding dict, got {type(embedding).__name__}")
    return _full_embedding(path, embedding)


def _full_embedding(path: Path | str, embedding: dict) -> tuple[np.ndarray, np.ndarray]:
    for key in ("full_lmk_faces_idx", "full_lmk_bary_coords"):
        if key not in embedding:
            raise ValueError(f"{path}: landmark embedding has no key '{key}'")
    faces = np.asarray(embedding["full_lmk_faces_idx"], dtype=np.int64).reshape(-1)
    bary = np.asarray(embedding["full_lmk_bary_coords"], dtype=np.float64).reshape(-1, 3)
    if len(faces) != 68 or len(bary) != 68:
        raise ValueError(f"{path}: landmark embedding has {len(faces)} points, expected 68")
    return faces, bary


def embedded_landmarks(path: Path | str, data: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """The pickle's own landmark embedding (this project's files), or None (FLAME's files)."""
    embedding = data.get("landmark_embedding")
    return None if embedding is None else _full_embedding(path, embedding)
