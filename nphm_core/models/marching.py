"""Mesh extraction of a signed distance field by marching cubes, dense and coarse-to-fine.

The SDF is sampled on a regular lattice of ``resolution`` points per axis spanning
``[bounds_min, bounds_max]`` (both bounds included, the same convention as the reference
NPHM code's ``resolution=256``), and the level set 0 is meshed with scikit-image's
Lewiner marching cubes. Lattice axis 0 is x, axis 1 y, axis 2 z; values are negative
inside, and faces are wound so that their normals point towards positive values.

:func:`extract_mesh_dense` evaluates every lattice point. :func:`extract_mesh` evaluates
a coarse lattice first and then, level by level, only the cells that may hold the
surface, and traces the surface on the final lattice; it returns the same mesh as the
dense extraction whenever the SDF is ``lipschitz``-Lipschitz and every connected piece of
the surface separates two neighbouring points of the last-but-one lattice (see below): a
detached piece thinner than that lattice's spacing everywhere (a small bubble, or a thin
sheet passing between its points) may be missed; a thin part of a larger piece is not.

Resolution rule of the coarse-to-fine extraction: the lattices are nested, each level
halving the spacing, so ``resolution - 1`` must equal ``(coarse_resolution - 1) * 2**levels``
for an integer ``levels >= 0`` (with the default ``coarse_resolution=33``: 33, 65, 129,
257, 513, ...; the reference's 256 becomes 257). Other resolutions raise ValueError.

Why the coarse-to-fine mesh equals the dense one. The Lewiner marching cubes output for a
cell depends only on the values at that cell's 8 corners: the case index on the signs
(``value > 0``), edge vertices, ambiguity tests and centre vertices on the values. Cells
whose corners all have the same sign emit nothing. So the mesh is unchanged if (a) every
cell that is mixed on the lattice handed to marching cubes has all its corners evaluated
and (b) every cell mixed on the dense lattice is among them.

Up to the last-but-one lattice, cells are pruned by the Lipschitz bound. A cell of spacing
``h`` (diagonal ``d = |h|``) contains no zero of ``f`` when its corners all satisfy
``f > t`` or all ``f < -t`` with ``t = lipschitz * (d / 2 + 2 * eps)``: every point ``p``
of the closed cell is within ``d / 2`` of a corner ``c``, so ``|f(p) - f(c)| <=
lipschitz * d / 2 < |f(c)|``; ``eps`` bounds how far the float32 points the SDF actually
receives are from the exact lattice points. Such a cell is not refined; all others are
split into 8 and every point of the finer lattice inside them is evaluated. A point that
is never evaluated lies in a cell that was not refined at some level; it gets the
multilinear interpolation of the coarser level, an average of values on the smallest
edge, face or cell of that coarser lattice holding it, all of which carry the cell's
strict sign. Values exactly 0 never pass the test, so zeros are always refined around.
On the last-but-one lattice every cell with corners of both signs thus has exact corners.

The final level, where a band of Lipschitz-refined cells would cost most of the
evaluations, is traced instead: the corners of the cells that are mixed on the
interpolated final lattice are evaluated, then, until nothing changes, the missing
corners of every cell that is mixed on the current values (exact where evaluated,
interpolated elsewhere). That ends with (a). For (b): marching-cubes triangles of
neighbouring cells meet on lattice edges whose ends differ in sign, and every cell holding
such an edge is mixed, so once one edge of a connected piece of the dense mesh has exact
ends the closure reaches all of its cells. Such an edge is found for every piece that
separates two corners ``a > 0 >= b`` of a cell of the last-but-one lattice (exact, from
the pruning above): the interpolated midpoint ``m`` of that edge differs in sign from
``a`` or ``b``, so the half-edge on that side is a seed and ``m`` is evaluated; then
``(a, m)`` or ``(m, b)`` changes sign with exact ends. A piece that separates no two
such points is the one thing the tracing can miss: one whose every part is thinner than
the last-but-one spacing, with all of that lattice's points on one side of it (a closed
bubble inside one cell, a detached sheet between two of its planes). Thin parts of a
piece that is seeded elsewhere are reached by the closure.
"""
from __future__ import annotations

import dataclasses
import itertools
import logging
from collections.abc import Callable

import numpy as np
from skimage.measure import marching_cubes

_LOG = logging.getLogger(__name__)

SdfFunction = Callable[[np.ndarray], np.ndarray]
"""(N, 3) float32 points -> (N,) float32 signed distance, negative inside."""

# Relative bound on the error of a float32 lattice coordinate: float32 rounding (2**-24)
# plus the float64 arithmetic that computes it, with margin.
_COORDINATE_RELATIVE_ERROR = 2.0**-23


@dataclasses.dataclass(frozen=True)
class ExtractedMesh:
    """A triangle mesh of the zero level set of an SDF.

    Attributes:
        vertices: (V, 3) float64 vertex positions, in the frame and units of the lattice
            bounds; (0, 3) when the level set is empty.
        faces: (F, 3) int64 vertex indices, wound so that normals point towards positive
            SDF (outwards); (0, 3) when the level set is empty.
        evaluations: number of points the SDF function was evaluated on.
    """

    vertices: np.ndarray
    faces: np.ndarray
    evaluations: int


def grid_points(bounds_min, bounds_max, resolution) -> np.ndarray:
    """The lattice the extraction samples, as points.

    Args:
        bounds_min: (3,) float lower corner of the lattice, in SDF units.
        bounds_max: (3,) float upper corner, larger than bounds_min on every axis.
        resolution: R, lattice points per axis (at least 2), both bounds included.

    Returns:
        (R, R, R, 3) float32 points; ``points[i, j, k]`` is
        ``bounds_min + (i, j, k) * (bounds_max - bounds_min) / (R - 1)``, bitwise the
        points :func:`extract_mesh_dense` passes to the SDF.
    """
    low, high = _validated_bounds(bounds_min, bounds_max)
    _check_resolution(resolution, "resolution")
    axes = _lattice_axes(low, high, resolution)
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).astype(np.float32)


def extract_mesh_dense(
    sdf: SdfFunction, bounds_min, bounds_max, resolution: int, batch_points: int = 262144
) -> ExtractedMesh:
    """Mesh the zero level set of an SDF sampled at every lattice point.

    Args:
        sdf: maps (N, 3) float32 points to (N,) float32 signed distances, negative inside;
            called with N <= batch_points.
        bounds_min: (3,) float lower corner of the lattice, in SDF units.
        bounds_max: (3,) float upper corner, larger than bounds_min on every axis.
        resolution: R, lattice points per axis (at least 2), both bounds included.
        batch_points: most points passed to ``sdf`` in one call.

    Returns:
        The :class:`ExtractedMesh`, with ``evaluations = R**3``.

    Raises:
        ValueError: on bad arguments, or when ``sdf`` returns a wrong shape or non-finite
            values.
    """
    low, high = _validated_bounds(bounds_min, bounds_max)
    _check_resolution(resolution, "resolution")
    _check_batch_points(batch_points)
    values = _evaluate_lattice(sdf, _lattice_axes(low, high, resolution), batch_points)
    return _mesh_from_lattice(values, low, _spacing(low, high, resolution), values.size)


def extract_mesh(
    sdf: SdfFunction,
    bounds_min,
    bounds_max,
    resolution: int,
    coarse_resolution: int = 33,
    lipschitz: float = 1.5,
    batch_points: int = 262144,
) -> ExtractedMesh:
    """Mesh the zero level set of an SDF, evaluating it only near the surface.

    Evaluates the SDF on a coarse lattice of ``coarse_resolution`` points per axis, then
    halves the spacing level by level up to ``resolution``, evaluating only the cells
    that may hold the surface (see the module docstring for the rule and the proof).
    The result equals :func:`extract_mesh_dense` (same vertices and faces, bitwise)
    whenever ``|sdf(p) - sdf(q)| <= lipschitz * |p - q|`` on the lattice points (a true
    SDF has Lipschitz constant 1, a learned one may exceed it) and every connected piece
    of the surface has points of the last-but-one lattice on both sides; a detached piece
    thinner than that lattice's spacing everywhere may be missed.

    Args:
        sdf: maps (N, 3) float32 points to (N,) float32 signed distances, negative inside;
            called with N <= batch_points, each lattice point at most once.
        bounds_min: (3,) float lower corner of the lattice, in SDF units.
        bounds_max: (3,) float upper corner, larger than bounds_min on every axis.
        resolution: R, lattice points per axis of the final lattice, with
            ``R - 1 = (coarse_resolution - 1) * 2**levels`` for an integer levels >= 0.
        coarse_resolution: lattice points per axis of the first level (at least 2).
        lipschitz: assumed Lipschitz constant of ``sdf`` (SDF units per unit length), > 0.
        batch_points: most points passed to ``sdf`` in one call.

    Returns:
        The :class:`ExtractedMesh`; ``evaluations`` counts the distinct lattice points
        evaluated over all levels.

    Raises:
        ValueError: on bad arguments, or when ``sdf`` returns a wrong shape or non-finite
            values.
    """
    low, high = _validated_bounds(bounds_min, bounds_max)
    _check_resolution(resolution, "resolution")
    _check_resolution(coarse_resolution, "coarse_resolution")
    levels = _refinement_levels(resolution, coarse_resolution)
    if not (np.isfinite(lipschitz) and lipschitz > 0):
        raise ValueError(f"lipschitz must be a finite positive number, got {lipschitz}")
    _check_batch_points(batch_points)

    final_axes = _lattice_axes(low, high, resolution)
    final_spacing = _spacing(low, high, resolution)
    coordinate_error = _COORDINATE_RELATIVE_ERROR * float(np.linalg.norm(np.maximum(np.abs(low), np.abs(high))))

    # Level lattices are sub-lattices of the final one, so every evaluated point is
    # bitwise the point the dense extraction evaluates there.
    stride = 2**levels
    values = _evaluate_lattice(sdf, tuple(axis[::stride] for axis in final_axes), batch_points)
    evaluated = np.ones(values.shape, dtype=bool)
    evaluations = values.size

    for level in range(levels - 1):
        half_diagonal = 0.5 * stride * float(np.linalg.norm(final_spacing))
        threshold = _float32_at_least(lipschitz * (half_diagonal + 2.0 * coordinate_error))
        refined_cells = _cells_to_refine(values, evaluated, threshold)
        stride //= 2
        level_axes = tuple(axis[::stride] for axis in final_axes)
        values = _upsample(values)
        evaluated = _coarse_points_on_fine(evaluated)
        new_points = _points_of_cells(refined_cells) & ~evaluated
        evaluations += _evaluate_into(values, np.flatnonzero(new_points), sdf, level_axes, batch_points)
        evaluated |= new_points
        _LOG.debug(
            "level %d/%d: %d of %d cells refined, %d new points on the %d^3 lattice",
            level + 1, levels, int(refined_cells.sum()), refined_cells.size, int(new_points.sum()), values.shape[0],
        )
    if levels:
        values, traced = _trace_final_level(values, evaluated, sdf, final_axes, batch_points)
        evaluations += traced
    _LOG.info(
        "coarse-to-fine %d^3 from %d^3: %d evaluations (%.1fx fewer than dense)",
        resolution, coarse_resolution, evaluations, resolution**3 / evaluations,
    )
    return _mesh_from_lattice(values, low, final_spacing, evaluations)


def _validated_bounds(bounds_min, bounds_max) -> tuple[np.ndarray, np.ndarray]:
    """(3,) float64 lower and upper lattice corners, checked."""
    low = np.asarray(bounds_min, dtype=np.float64)
    high = np.asarray(bounds_max, dtype=np.float64)
    if low.shape != (3,) or high.shape != (3,):
        raise ValueError(f"bounds_min and bounds_max must have shape (3,), got {low.shape} and {high.shape}")
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError(f"bounds must be finite, got bounds_min={low.tolist()} bounds_max={high.tolist()}")
    if not (low < high).all():
        raise ValueError(f"bounds_min must be below bounds_max on every axis, got {low.tolist()} and {high.tolist()}")
    return low, high


def _check_resolution(resolution, name: str) -> None:
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 2:
        raise ValueError(f"{name} must be an integer of at least 2 lattice points per axis, got {resolution!r}")


def _check_batch_points(batch_points) -> None:
    if isinstance(batch_points, bool) or not isinstance(batch_points, (int, np.integer)) or batch_points < 1:
        raise ValueError(f"batch_points must be a positive integer, got {batch_points!r}")


def _refinement_levels(resolution: int, coarse_resolution: int) -> int:
    """Number of 2x refinements from the coarse lattice to the final one."""
    if resolution < coarse_resolution:
        raise ValueError(f"resolution ({resolution}) must be at least coarse_resolution ({coarse_resolution})")
    cells, coarse_cells = resolution - 1, coarse_resolution - 1
    levels = 0
    while coarse_cells * 2 ** (levels + 1) <= cells:
        levels += 1
    if coarse_cells * 2**levels != cells:
        lower = coarse_cells * 2**levels + 1
        raise ValueError(
            f"resolution - 1 = {cells} must be (coarse_resolution - 1) * 2**levels = {coarse_cells} * 2**levels; "
            f"nearest valid resolutions are {lower} and {2 * lower - 1}"
        )
    return levels


def _spacing(low: np.ndarray, high: np.ndarray, resolution: int) -> np.ndarray:
    """(3,) float64 distance between neighbouring lattice points per axis."""
    return (high - low) / (resolution - 1)


def _lattice_axes(low: np.ndarray, high: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis (R,) float64 lattice coordinates, first and last exactly the bounds."""
    spacing = _spacing(low, high, resolution)
    axes = []
    for dim in range(3):
        axis = low[dim] + np.arange(resolution) * spacing[dim]
        axis[-1] = high[dim]
        axes.append(axis)
    return tuple(axes)


def _evaluate_lattice(sdf: SdfFunction, axes, batch_points: int) -> np.ndarray:
    """(n0, n1, n2) float32 SDF values at every point of the lattice with these per-axis coordinates."""
    shape = tuple(axis.size for axis in axes)
    values = np.empty(shape, dtype=np.float32)
    flat_values = values.reshape(-1)
    for start in range(0, flat_values.size, batch_points):
        stop = min(start + batch_points, flat_values.size)
        flat_values[start:stop] = _evaluate(sdf, axes, shape, np.arange(start, stop))
    return values


def _evaluate(sdf: SdfFunction, axes, shape: tuple[int, int, int], flat_indices: np.ndarray) -> np.ndarray:
    """SDF values at lattice points given by flat (C-order) indices.

    Args:
        sdf: the SDF function.
        axes: per-axis float64 coordinates of the lattice, lengths ``shape``.
        shape: (3,) lattice points per axis.
        flat_indices: (N,) int64 flat indices into ``shape``; one batch.

    Returns:
        (N,) float32 values.
    """
    index_x, index_y, index_z = np.unravel_index(flat_indices, shape)
    points = np.empty((flat_indices.size, 3), dtype=np.float32)
    points[:, 0] = axes[0][index_x]
    points[:, 1] = axes[1][index_y]
    points[:, 2] = axes[2][index_z]
    values = np.asarray(sdf(points))
    if values.shape != (flat_indices.size,):
        count = flat_indices.size
        raise ValueError(f"sdf returned shape {values.shape} for {count} points; expected ({count},)")
    values = values.astype(np.float32, copy=False)
    non_finite = int(np.count_nonzero(~np.isfinite(values)))
    if non_finite:
        raise ValueError(f"sdf returned {non_finite} non-finite values (NaN or inf) for {flat_indices.size} points")
    return values


def _evaluate_into(values: np.ndarray, flat_indices: np.ndarray, sdf: SdfFunction, axes, batch_points: int) -> int:
    """Write the SDF at the lattice points with these flat indices into ``values``, in
    batches; returns how many points were evaluated."""
    for start in range(0, flat_indices.size, batch_points):
        batch = flat_indices[start : start + batch_points]
        np.put(values, batch, _evaluate(sdf, axes, values.shape, batch))
    return int(flat_indices.size)


def _trace_final_level(
    coarse_values: np.ndarray, coarse_evaluated: np.ndarray, sdf: SdfFunction, axes, batch_points: int
) -> tuple[np.ndarray, int]:
    """The final lattice, exact at every corner of its mixed cells (module docstring).

    Args:
        coarse_values: (n, n, n) float32 values of the last-but-one lattice.
        coarse_evaluated: (n, n, n) bool, True where they hold the SDF itself.
        sdf: the SDF function.
        axes: per-axis float64 coordinates of the final (2n-1)^3 lattice.
        batch_points: most points per ``sdf`` call.

    Returns:
        (2n-1, 2n-1, 2n-1) float32 values and the number of points evaluated.
    """
    values = _upsample(coarse_values)
    seeds = _mixed_cells(values)
    known = _coarse_points_on_fine(coarse_evaluated)
    indices = np.flatnonzero(_corners_of_cells(seeds) & ~known)
    evaluations, rounds = 0, 0
    while indices.size:
        evaluations += _evaluate_into(values, indices, sdf, axes, batch_points)
        known.flat[indices] = True
        rounds += 1
        # Only cells with a corner just evaluated can have become mixed: look at those,
        # in the box around them (indices stay ascending, as flatnonzero gives them).
        changed = np.unravel_index(indices, values.shape)
        low = [max(int(axis.min()) - 1, 0) for axis in changed]
        high = [min(int(axis.max()) + 2, size) for axis, size in zip(changed, values.shape)]
        block = tuple(slice(a, b) for a, b in zip(low, high))
        local = np.nonzero(_corners_of_cells(_mixed_cells(values[block])) & ~known[block])
        indices = np.ravel_multi_index(tuple(axis + start for axis, start in zip(local, low)), values.shape)
    _LOG.debug(
        "final level traced: %d seed cells, %d points in %d rounds on the %d^3 lattice",
        int(seeds.sum()), evaluations, rounds, values.shape[0],
    )
    return values, evaluations


def _coarse_points_on_fine(mask: np.ndarray) -> np.ndarray:
    """(2n-1, 2n-1, 2n-1) bool: a (n, n, n) lattice's mask on the 2x finer lattice, False
    at the new points."""
    fine = np.zeros(tuple(2 * size - 1 for size in mask.shape), dtype=bool)
    fine[::2, ::2, ::2] = mask
    return fine


def _mixed_cells(values: np.ndarray) -> np.ndarray:
    """(n-1, n-1, n-1) bool cells whose corners are not all of one sign (``> 0`` or not),
    the cells marching cubes emits triangles for."""
    positive = values > 0
    return ~(_all_corners(positive) | _all_corners(~positive))


def _corners_of_cells(cells: np.ndarray) -> np.ndarray:
    """(n, n, n) bool points that are a corner of a True cell of (n-1, n-1, n-1) ``cells``."""
    corners = np.zeros(tuple(size + 1 for size in cells.shape), dtype=bool)
    for dx, dy, dz in itertools.product((0, 1), repeat=3):
        corners[dx : dx + cells.shape[0], dy : dy + cells.shape[1], dz : dz + cells.shape[2]] |= cells
    return corners


def _float32_at_least(value: float) -> np.float32:
    """The smallest float32 >= value, so float32 comparisons keep the bound's safety."""
    rounded = np.float32(value)
    if float(rounded) < value:
        rounded = np.nextafter(rounded, np.float32(np.inf))
    return rounded


def _all_corners(mask: np.ndarray) -> np.ndarray:
    """(n-1, n-1, n-1) bool cells whose 8 corners are all True in a (n, n, n) bool lattice."""
    cells = np.ones(tuple(size - 1 for size in mask.shape), dtype=bool)
    for dx, dy, dz in itertools.product((0, 1), repeat=3):
        cells &= mask[dx : mask.shape[0] - 1 + dx, dy : mask.shape[1] - 1 + dy, dz : mask.shape[2] - 1 + dz]
    return cells


def _cells_to_refine(values: np.ndarray, evaluated: np.ndarray, threshold: np.float32) -> np.ndarray:
    """Cells with evaluated corners that may contain the zero level set.

    Args:
        values: (n, n, n) float32 lattice values.
        evaluated: (n, n, n) bool, True where ``values`` holds the SDF itself.
        threshold: float32 bound; a cell whose corners are all > threshold or all
            < -threshold holds no zero.

    Returns:
        (n-1, n-1, n-1) bool cells to split. Cells with an unevaluated corner lie inside a
        coarser cell that held no zero and are never refined.
    """
    return _all_corners(evaluated) & ~(_all_corners(values > threshold) | _all_corners(values < -threshold))


def _upsample(values: np.ndarray) -> np.ndarray:
    """(2n-1, 2n-1, 2n-1) float32 multilinear interpolation of a (n, n, n) lattice.

    Done separably in place, axis by axis: a new point gets the mean of its two
    neighbours along the axis. ``(a + b) * 0.5`` is nonzero with the sign of a and b when
    they share a strict sign, even for subnormal or huge values.
    """
    half = np.float32(0.5)
    fine = np.empty(tuple(2 * size - 1 for size in values.shape), dtype=np.float32)
    fine[::2, ::2, ::2] = values
    fine[1::2, ::2, ::2] = (fine[:-1:2, ::2, ::2] + fine[2::2, ::2, ::2]) * half
    fine[:, 1::2, ::2] = (fine[:, :-1:2, ::2] + fine[:, 2::2, ::2]) * half
    fine[:, :, 1::2] = (fine[:, :, :-1:2] + fine[:, :, 2::2]) * half
    return fine


def _points_of_cells(cells: np.ndarray) -> np.ndarray:
    """Points of the 2x finer lattice inside (or on the boundary of) the given cells.

    Args:
        cells: (n-1, n-1, n-1) bool cells of a lattice with n points per axis.

    Returns:
        (2n-1, 2n-1, 2n-1) bool; cell (i, j, k) covers fine points 2i..2i+2 on each axis.
    """
    points = cells
    for axis in range(3):
        moved = np.moveaxis(points, axis, 0)
        fine = np.zeros((2 * moved.shape[0] + 1,) + moved.shape[1:], dtype=bool)
        for offset in range(3):
            fine[offset : offset + 2 * moved.shape[0] : 2] |= moved
        points = np.moveaxis(fine, 0, axis)
    return np.ascontiguousarray(points)


def _mesh_from_lattice(values: np.ndarray, low: np.ndarray, spacing: np.ndarray, evaluations: int) -> ExtractedMesh:
    """Marching cubes of the level 0 of a (R, R, R) float32 lattice, in world units."""
    if not (values.max() > 0 and values.min() <= 0):
        _LOG.info("level set 0 is empty: no sign change on the %d^3 lattice", values.shape[0])
        return ExtractedMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), int(evaluations))
    # skimage's default winding ('descent') puts normals on the side of larger values,
    # i.e. outwards for an SDF that is negative inside (checked by a test).
    vertex_indices, faces, _, _ = marching_cubes(values, level=0.0)
    vertices = low + vertex_indices.astype(np.float64) * spacing
    return ExtractedMesh(vertices, faces.astype(np.int64), int(evaluations))
