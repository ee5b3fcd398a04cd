"""The paper's linear baselines: Global PCA and Local PCA of registrations.

Inputs are registrations: meshes in one shared topology with V vertices, in the NPHM
canonical frame (FLAME frame x 4, +y up, +z out of the face), NPHM units.

* Global PCA: one PCA of the subjects' neutral registrations (identity) and one of the
  expression deltas, posed registration minus the same subject's neutral registration.
* Local PCA: the registration cut into regions around K anchors, one PCA per region plus
  one global member, blended with NPHM's Gaussian weights (paper sec. 4.1): for vertex v
  the log-weights are ``-||v - a_k||^2 / blend_scale`` for the anchors and
  ``-global_distance_sq / blend_scale`` for the global member, softmaxed over members.
  Expressions use the same regional construction on the deltas.

Every model here is linear in its coefficients, so each fitted model is one
:class:`LinearShapeModel` (a mean and a basis over all V vertices). Local PCA's blend of
regional PCAs is collapsed into such a model, so fitting code treats both baselines alike.
"""
from __future__ import annotations

import dataclasses
import functools
import logging
import pickle
import zipfile
import zlib
from pathlib import Path

import numpy as np
import scipy.spatial.distance
import scipy.special

from nphm_core.pipeline.atomic import write_npz
from nphm_core.pipeline.errors import one_line

logger = logging.getLogger(__name__)

_GRAM_CHUNK = 1 << 16
"""Coordinate columns per block when forming float64 products with a float32 basis; bounds
the float64 copy at C x 65536 values instead of C x 3V."""

_RANK_TOLERANCE = 10.0 * float(np.finfo(np.float32).eps)
"""Basis directions whose singular value is below this times the largest (times C) are
float32 round-off, not shape; :meth:`LinearShapeModel.project` ignores them."""

_MEMBER_FILES = {"identity": "identity.npz", "expression": "expression.npz"}


@dataclasses.dataclass(frozen=True, eq=False)
class LinearShapeModel:
    """A shape model linear in its coefficients: ``vertices = mean + sum_c coeff_c * basis_c``.

    Frame and units are those of the training data (NPHM canonical frame, NPHM units).
    Components are scaled so that the coefficients of the training samples are roughly
    N(0, 1) (a PCA component is its principal direction times its standard deviation).

    Attributes:
        mean: (V, 3) float32 mean vertices; for an expression model the mean delta.
        basis: (C, V, 3) float32 per-component vertex offsets.
    """

    mean: np.ndarray
    basis: np.ndarray

    def __post_init__(self) -> None:
        mean = np.ascontiguousarray(self.mean, dtype=np.float32)
        basis = np.ascontiguousarray(self.basis, dtype=np.float32)
        if mean.ndim != 2 or mean.shape[1] != 3:
            raise ValueError(f"mean must be (V, 3), got {mean.shape}")
        if basis.ndim != 3 or basis.shape[1:] != mean.shape:
            raise ValueError(f"basis must be (C, {mean.shape[0]}, 3) to match mean, got {basis.shape}")
        if not (np.isfinite(mean).all() and np.isfinite(basis).all()):
            raise ValueError("mean and basis must be finite")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "basis", basis)

    @property
    def components(self) -> int:
        """C, the number of coefficients."""
        return self.basis.shape[0]

    @property
    def vertex_count(self) -> int:
        """V, the number of vertices."""
        return self.mean.shape[0]

    def reconstruct(self, coefficients: np.ndarray) -> np.ndarray:
        """Vertices for coefficients.

        Args:
            coefficients: (C,) or (B, C).

        Returns:
            (V, 3) or (B, V, 3) float32, the model's frame and units.
        """
        coefficients = np.asarray(coefficients, dtype=np.float32)
        if coefficients.ndim not in (1, 2) or coefficients.shape[-1] != self.components:
            raise ValueError(
                f"coefficients must be ({self.components},) or (B, {self.components}), got {coefficients.shape}"
            )
        offsets = coefficients @ self.basis.reshape(self.components, self.mean.size)
        return self.mean + offsets.reshape(coefficients.shape[:-1] + self.mean.shape)

    def project(self, vertices: np.ndarray, regularisation: float = 0.0) -> np.ndarray:
        """Least-squares coefficients of vertices, with an optional ridge penalty.

        Minimises ``||reconstruct(c) - vertices||^2 + regularisation * ||c||^2``, the first
        term summed over all V x 3 coordinates (squared NPHM units). Directions the basis
        does not span beyond float32 round-off get coefficient 0 (a pseudo-inverse), so
        zero or linearly dependent components are harmless.

        Args:
            vertices: (V, 3) or (B, V, 3), same topology, frame and units as the model.
            regularisation: ridge weight >= 0.

        Returns:
            (C,) or (B, C) float64 coefficients.
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        if vertices.ndim not in (2, 3) or vertices.shape[-2:] != self.mean.shape:
            raise ValueError(f"vertices must be {self.mean.shape} or (B, {self.vertex_count}, 3), got {vertices.shape}")
        if not regularisation >= 0.0:
            raise ValueError(f"regularisation must be >= 0, got {regularisation}")
        residual = (vertices - self.mean).reshape(-1, self.mean.size)
        basis_times_residual = _times_basis_transpose(residual, self.basis.reshape(self.components, self.mean.size))
        eigenvalues, eigenvectors = self._gram_eigen
        kept = eigenvalues > self._rank_cutoff
        inverse = np.where(kept, 1.0 / np.where(kept, eigenvalues + regularisation, 1.0), 0.0)
        coefficients = ((basis_times_residual @ eigenvectors) * inverse) @ eigenvectors.T
        return coefficients.reshape(vertices.shape[:-2] + (self.components,))

    @functools.cached_property
    def _gram_eigen(self) -> tuple[np.ndarray, np.ndarray]:
        """Eigen-decomposition of the (C, C) float64 Gram matrix basis @ basis.T, once per model."""
        flat = self.basis.reshape(self.components, self.mean.size)
        gram = np.zeros((self.components, self.components))
        for start in range(0, flat.shape[1], _GRAM_CHUNK):
            block = flat[:, start:start + _GRAM_CHUNK].astype(np.float64)
            gram += block @ block.T
        return np.linalg.eigh(gram)

    @property
    def _rank_cutoff(self) -> float:
        eigenvalues = self._gram_eigen[0]
        largest = float(eigenvalues[-1]) if eigenvalues.size else 0.0
        return largest * (max(self.components, 1) * _RANK_TOLERANCE) ** 2

    def save(self, path: Path | str) -> None:
        """Write a compressed npz with arrays ``mean`` and ``basis`` (atomically)."""
        write_npz(path, mean=self.mean, basis=self.basis)

    @classmethod
    def load(cls, path: Path | str) -> LinearShapeModel:
        """Read a file written by :meth:`save`.

        Raises:
            ValueError: missing or unreadable file, missing array, wrong shapes or
                non-finite values; one line naming the file and the problem.
        """
        arrays = _read_npz(Path(path), ("mean", "basis"))
        return _model_from_arrays(Path(path), arrays["mean"], arrays["basis"], "")


@dataclasses.dataclass(frozen=True, eq=False)
class HeadPCA:
    """An identity model plus an expression model over the same registration topology.

    Attributes:
        identity: model of neutral registrations, (V, 3) vertices, NPHM canonical frame
            and units.
        expression: model of expression deltas (posed minus the same subject's neutral),
            same V, same frame and units.
    """

    identity: LinearShapeModel
    expression: LinearShapeModel

    def __post_init__(self) -> None:
        if self.identity.vertex_count != self.expression.vertex_count:
            raise ValueError(
                f"identity has {self.identity.vertex_count} vertices, expression {self.expression.vertex_count}"
            )

    def vertices(self, identity_coefficients: np.ndarray, expression_coefficients: np.ndarray) -> np.ndarray:
        """Posed vertices: identity reconstruction plus the expression delta.

        Args:
            identity_coefficients: (C_id,) or (B, C_id).
            expression_coefficients: (C_ex,) or (B, C_ex); a single vector broadcasts
                against a batch of the other.

        Returns:
            (V, 3) or (B, V, 3) float32, NPHM canonical frame and units.
        """
        return self.identity.reconstruct(identity_coefficients) + self.expression.reconstruct(expression_coefficients)

    def save(self, path: Path | str) -> None:
        """Write both models.

        A path ending in ``.npz`` gets one archive (arrays ``identity_mean``,
        ``identity_basis``, ``expression_mean``, ``expression_basis``); any other path is a
        directory holding ``identity.npz`` and ``expression.npz``, each readable by
        :meth:`LinearShapeModel.load`.
        """
        path = Path(path)
        if path.suffix == ".npz":
            write_npz(
                path,
                identity_mean=self.identity.mean,
                identity_basis=self.identity.basis,
                expression_mean=self.expression.mean,
                expression_basis=self.expression.basis,
            )
            return
        path.mkdir(parents=True, exist_ok=True)
        self.identity.save(path / _MEMBER_FILES["identity"])
        self.expression.save(path / _MEMBER_FILES["expression"])

    @classmethod
    def load(cls, path: Path | str) -> HeadPCA:
        """Read what :meth:`save` wrote at ``path`` (an ``.npz`` archive or a directory).

        Raises:
            ValueError: one line naming the file and the problem.
        """
        path = Path(path)
        if path.suffix != ".npz":
            return cls(
                identity=LinearShapeModel.load(path / _MEMBER_FILES["identity"]),
                expression=LinearShapeModel.load(path / _MEMBER_FILES["expression"]),
            )
        keys = tuple(f"{name}_{array}" for name in _MEMBER_FILES for array in ("mean", "basis"))
        arrays = _read_npz(path, keys)
        identity = _model_from_arrays(path, arrays["identity_mean"], arrays["identity_basis"], "identity_")
        expression = _model_from_arrays(path, arrays["expression_mean"], arrays["expression_basis"], "expression_")
        try:
            return cls(identity=identity, expression=expression)
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from error


def fit_pca(samples: np.ndarray, components: int) -> LinearShapeModel:
    """PCA of vertex sets in one topology (SVD of the centred data, float64).

    Args:
        samples: (S, V, 3) S >= 2 registrations (or expression deltas), any frame/units.
        components: wanted C >= 0; capped at S - 1 (logged), the most a centred set of S
            samples can span. Components past the data's rank are zero.

    Returns:
        A model with ``mean`` (V, 3) the sample mean and ``basis`` (C, V, 3) the principal
        directions in order of decreasing variance, each times its standard deviation
        (ddof 1), sign fixed so that its largest-magnitude entry is positive.
    """
    samples = _check_samples(samples)
    components = _capped_components(components, samples.shape[0], "PCA")
    sample_count, vertex_count = samples.shape[:2]
    flat = samples.reshape(sample_count, -1)
    mean = flat.mean(axis=0)
    _, singular_values, directions = np.linalg.svd(flat - mean, full_matrices=False)
    available = min(components, directions.shape[0])
    directions = directions[:available]
    # SVD signs are arbitrary; fix them so refits of the same data give the same basis.
    largest = np.abs(directions).argmax(axis=1)
    directions = directions * np.sign(directions[np.arange(available), largest])[:, None]
    basis = np.zeros((components, flat.shape[1]))
    basis[:available] = directions * (singular_values[:available] / np.sqrt(sample_count - 1))[:, None]
    return LinearShapeModel(mean=mean.reshape(vertex_count, 3), basis=basis.reshape(components, vertex_count, 3))


def blend_weights(
    template_vertices: np.ndarray,
    anchor_positions: np.ndarray,
    blend_scale: float = 0.01,
    global_distance_sq: float = 0.2,
) -> np.ndarray:
    """NPHM's ensemble blend weights of the K anchors and the global member per point.

    ``w = softmax(l)`` over members with ``l_k = -||x - a_k||^2 / blend_scale`` and
    ``l_global = -global_distance_sq / blend_scale``, computed with log-sum-exp, so points
    far from every anchor get the global member instead of 0 / 0.

    Args:
        template_vertices: (V, 3) points, NPHM canonical frame and units.
        anchor_positions: (K, 3) anchors, same frame and units.
        blend_scale: > 0, squared NPHM units (reference 0.01).
        global_distance_sq: the global member's constant squared distance (reference 0.2).

    Returns:
        (V, K + 1) float64 weights, rows sum to 1, column k for anchor k, the global
        member last.
    """
    template_vertices = _check_points(template_vertices, "template_vertices")
    anchor_positions = _check_points(anchor_positions, "anchor_positions")
    if not blend_scale > 0.0:
        raise ValueError(f"blend_scale must be > 0, got {blend_scale}")
    squared_distances = scipy.spatial.distance.cdist(template_vertices, anchor_positions, "sqeuclidean")
    global_column = np.full((template_vertices.shape[0], 1), float(global_distance_sq))
    log_weights = -np.concatenate([squared_distances, global_column], axis=1) / blend_scale
    return scipy.special.softmax(log_weights, axis=1)


def fit_local_pca(
    samples: np.ndarray,
    anchor_positions: np.ndarray,
    template_vertices: np.ndarray,
    components_per_region: int,
    blend_scale: float = 0.01,
    global_distance_sq: float = 0.2,
    coverage: float = 1e-3,
    global_components: int | None = None,
) -> LinearShapeModel:
    """Local PCA: one PCA per anchor region plus a global one, blended, collapsed into one model.

    Member k (anchor k, or the global member) covers the vertices where its blend weight
    (:func:`blend_weights` on ``template_vertices``) is >= ``coverage``; the global member
    covers every vertex. Each member gets a PCA (:func:`fit_pca`) of its covered vertices.
    Vertex v is reconstructed as ``sum_k w~_k(v) recon_k(v)`` over the members covering v,
    with ``w~`` the weights renormalised over those members. That is linear in the
    members' coefficients, so the result is one :class:`LinearShapeModel`: its mean is the
    blend of the regional means, and each regional component becomes a basis row that is
    the component on its covered vertices times ``w~_k``, zero elsewhere.

    Args:
        samples: (S, V, 3) S >= 2 registrations or expression deltas, NPHM canonical frame
            and units.
        anchor_positions: (K, 3) anchor positions on ``template_vertices`` (anchors are
            vertex positions there), same frame and units.
        template_vertices: (V, 3) where the blend weights are computed: the mean neutral
            registration.
        components_per_region: C_local >= 0 per anchor region, capped at S - 1.
        blend_scale, global_distance_sq: see :func:`blend_weights`.
        coverage: in (0, 1], the smallest blend weight at which a member covers a vertex.
        global_components: C_global for the global member; ``None`` uses
            ``components_per_region``. Capped at S - 1.

    Returns:
        A model with ``K * C_local + C_global`` components, laid out member by member:
        anchor 0's components, anchor 1's, ..., the global member's last.

    Raises:
        ValueError: bad shapes or parameters, or an anchor covering no vertex.
    """
    samples = _check_samples(samples)
    template_vertices = _check_points(template_vertices, "template_vertices")
    if template_vertices.shape[0] != samples.shape[1]:
        raise ValueError(f"template_vertices has {template_vertices.shape[0]} vertices, samples {samples.shape[1]}")
    if not 0.0 < coverage <= 1.0:
        raise ValueError(f"coverage must be in (0, 1], got {coverage}")
    sample_count = samples.shape[0]
    local_components = _capped_components(components_per_region, sample_count, "Local PCA regions")
    if global_components is None:
        global_components = local_components
    global_components = _capped_components(global_components, sample_count, "Local PCA global member")

    weights = blend_weights(template_vertices, anchor_positions, blend_scale, global_distance_sq)
    covered = weights >= coverage
    covered[:, -1] = True
    empty = np.flatnonzero(~covered.any(axis=0))
    if empty.size:
        raise ValueError(
            f"anchor {int(empty[0])} covers no vertex at coverage {coverage} (is it on template_vertices?)"
        )
    renormalised = np.where(covered, weights, 0.0)
    renormalised /= renormalised.sum(axis=1, keepdims=True)

    member_components = [local_components] * (weights.shape[1] - 1) + [global_components]
    vertex_count = samples.shape[1]
    mean = np.zeros((vertex_count, 3))
    basis = np.zeros((sum(member_components), vertex_count, 3), dtype=np.float32)
    row = 0
    for member, member_component_count in enumerate(member_components):
        vertex_ids = np.flatnonzero(covered[:, member])
        regional = fit_pca(samples[:, vertex_ids], member_component_count)
        member_weights = renormalised[vertex_ids, member][:, None]
        mean[vertex_ids] += member_weights * regional.mean
        basis[row:row + member_component_count, vertex_ids] = regional.basis * member_weights.astype(np.float32)
        row += member_component_count
    logger.info(
        "Local PCA: %d anchors, %.1f vertices covered per anchor on average, %d + %d components",
        len(member_components) - 1,
        covered[:, :-1].sum() / max(len(member_components) - 1, 1),
        sum(member_components[:-1]),
        global_components,
    )
    return LinearShapeModel(mean=mean, basis=basis)


def expression_deltas(
    neutral_registrations: np.ndarray, posed_registrations: np.ndarray, subject_of_posed: np.ndarray
) -> np.ndarray:
    """Expression deltas: each posed registration minus its subject's neutral one.

    Args:
        neutral_registrations: (S, V, 3), one per subject, NPHM canonical frame and units.
        posed_registrations: (E, V, 3), same topology, frame and units.
        subject_of_posed: (E,) int index into ``neutral_registrations`` per posed one.

    Returns:
        (E, V, 3) float64 deltas, NPHM units.
    """
    neutral_registrations = np.asarray(neutral_registrations, dtype=np.float64)
    posed_registrations = np.asarray(posed_registrations, dtype=np.float64)
    subject_of_posed = np.asarray(subject_of_posed)
    subject_count, posed_count = neutral_registrations.shape[0], posed_registrations.shape[0]
    if neutral_registrations.ndim != 3 or posed_registrations.shape[1:] != neutral_registrations.shape[1:]:
        raise ValueError(
            f"registrations must be (S, V, 3) and (E, V, 3) with the same V, got "
            f"{neutral_registrations.shape} and {posed_registrations.shape}"
        )
    if subject_of_posed.shape != (posed_count,) or not np.issubdtype(subject_of_posed.dtype, np.integer):
        raise ValueError(f"subject_of_posed must be ({posed_count},) integers, got {subject_of_posed.shape}")
    if subject_of_posed.size and not (0 <= subject_of_posed.min() and subject_of_posed.max() < subject_count):
        raise ValueError(f"subject_of_posed must index the {subject_count} neutral registrations")
    return posed_registrations - neutral_registrations[subject_of_posed]


def _times_basis_transpose(rows: np.ndarray, flat_basis: np.ndarray) -> np.ndarray:
    """(B, C) float64 ``rows @ flat_basis.T`` for float64 (B, N) rows and a float32 (C, N) basis."""
    product = np.zeros((rows.shape[0], flat_basis.shape[0]))
    for start in range(0, flat_basis.shape[1], _GRAM_CHUNK):
        block = flat_basis[:, start:start + _GRAM_CHUNK].astype(np.float64)
        product += rows[:, start:start + _GRAM_CHUNK] @ block.T
    return product


def _capped_components(components: int, sample_count: int, what: str) -> int:
    if int(components) != components or components < 0:
        raise ValueError(f"components must be an integer >= 0, got {components}")
    if components > sample_count - 1:
        logger.info(
            "%s: %d components asked, capped at %d (S - 1 for %d samples)",
            what, components, sample_count - 1, sample_count,
        )
        return sample_count - 1
    return int(components)


def _check_samples(samples: np.ndarray) -> np.ndarray:
    samples = np.asarray(samples, dtype=np.float64)
    if samples.ndim != 3 or samples.shape[2] != 3:
        raise ValueError(f"samples must be (S, V, 3), got {samples.shape}")
    if samples.shape[0] < 2:
        raise ValueError(f"a PCA needs at least 2 samples, got {samples.shape[0]}")
    if not np.isfinite(samples).all():
        raise ValueError("samples must be finite")
    return samples


def _check_points(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"{name} must be finite")
    return points


def _read_npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Arrays ``keys`` of an npz; ValueError with one line naming ``path`` otherwise."""
    if not path.exists():
        raise ValueError(f"{path}: file not found")
    if not path.is_file():
        raise ValueError(f"{path}: not a file")
    unreadable = (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error, pickle.UnpicklingError)
    try:
        archive = np.load(path, allow_pickle=False)
    except unreadable as error:
        raise ValueError(f"{path}: not a readable npz archive ({one_line(error) or type(error).__name__})") from error
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: a single .npy array, not an npz archive of {', '.join(keys)}")
    with archive:
        missing = [key for key in keys if key not in archive.files]
        if missing:
            raise ValueError(f"{path}: missing array '{missing[0]}' (needs {', '.join(keys)})")
        try:
            return {key: archive[key] for key in keys}
        except unreadable as error:  # a truncated or damaged member shows up only when read
            raise ValueError(f"{path}: unreadable array ({one_line(error) or type(error).__name__})") from error


def _model_from_arrays(path: Path, mean: np.ndarray, basis: np.ndarray, prefix: str) -> LinearShapeModel:
    if not (np.issubdtype(mean.dtype, np.floating) and np.issubdtype(basis.dtype, np.floating)):
        raise ValueError(
            f"{path}: arrays '{prefix}mean' and '{prefix}basis' must be floating point, "
            f"got {mean.dtype} and {basis.dtype}"
        )
    try:
        return LinearShapeModel(mean=mean, basis=basis)
    except ValueError as error:
        raise ValueError(f"{path}: arrays '{prefix}mean'/'{prefix}basis': {error}") from error


