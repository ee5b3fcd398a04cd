"""Facial anchors of the local identity ensemble, chosen on the registration template.

The paper's identity model places K local SDF members on anchor points: symmetric pairs
(mirror images across the x = 0 plane of the canonical frame) plus anchors on the
symmetry axis. Anchors are vertex ids of the registration topology, so every subject's
registration gives its own anchor positions (the supervision of MLP_pos).

With symmetry on, the two anchors of a pair share one member MLP and the second sees
mirrored coordinates (x negated); with it off every anchor has its own MLP. ``count == 1``
is NPM: no local members, the global member alone (the paper's "K = 1" row).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from nphm_core.pipeline.atomic import write_npz

logger = logging.getLogger(__name__)

AXIS_SHARE = 7 / 39
"""Share of anchors on the symmetry axis (the reference's 7 of 39)."""


@dataclasses.dataclass(frozen=True)
class AnchorLayout:
    """Which registration vertices are anchors and which member MLP each one uses.

    Attributes:
        vertex_ids: (K,) int64 registration vertex ids.
        member: (K,) int64 index of the local member MLP anchor k runs (0..members-1).
        mirrored: (K,) bool, anchor k's member sees x-mirrored local coordinates.
        partner: (K,) int64 index of the mirror partner anchor, -1 on the symmetry axis.
        template_positions: (K, 3) float32 anchor positions on the template, canonical
            frame, NPHM units (for previews and initialisation; training uses the mean
            over subjects).
    """

    vertex_ids: np.ndarray
    member: np.ndarray
    mirrored: np.ndarray
    partner: np.ndarray
    template_positions: np.ndarray

    @property
    def count(self) -> int:
        return int(len(self.vertex_ids))

    @property
    def members(self) -> int:
        """Distinct local member MLPs (pairs share one when symmetric)."""
        return int(self.member.max()) + 1 if self.count else 0

    @property
    def symmetric(self) -> bool:
        return bool(self.mirrored.any())

    def save(self, path: Path) -> None:
        write_npz(path, **{field.name: getattr(self, field.name) for field in dataclasses.fields(self)})

    @classmethod
    def load(cls, path: Path) -> AnchorLayout:
        try:
            with np.load(path) as data:
                return cls(**{field.name: data[field.name] for field in dataclasses.fields(cls)})
        except (OSError, KeyError, ValueError) as error:
            raise ValueError(f"{path}: not a readable anchor layout ({error})") from None


def split_anchor_count(count: int) -> tuple[int, int]:
    """(pairs, axis anchors) for ``count`` local anchors: 39 -> (16, 7), 26 -> (10, 6), 12 -> (5, 2)."""
    if count == 1:
        return 0, 0
    if count < 3:
        raise ValueError(f"anchor count {count}: use 1 (NPM, global member only) or at least 3")
    axis = max(1, round(count * AXIS_SHARE))
    if (count - axis) % 2:
        axis += 1
    return (count - axis) // 2, axis


def choose_anchors(
    vertices: np.ndarray,
    eligible: np.ndarray,
    count: int,
    symmetric: bool,
    face: np.ndarray | None = None,
    face_density: float = 1.5,
    axis_tolerance: float = 0.01,
) -> AnchorLayout:
    """Symmetric anchors spread over the template by farthest-point sampling.

    Args:
        vertices: (V, 3) template vertices, canonical frame, NPHM units (x = 0 is the
            symmetry plane).
        eligible: (V,) bool, vertices on the outer surface that may carry an anchor.
        count: K local anchors (1 for NPM: none).
        symmetric: pairs share weights and the second of a pair sees mirrored input.
        face: (V,) bool face region; distances there count ``face_density`` times, so
            the face gets about that many times denser anchors than the back of the head.
        face_density: see ``face``.
        axis_tolerance: |x| below which a vertex counts as on the axis (NPHM units).

    Axis anchors come first (farthest-point from the most frontal axis vertex), then
    pairs: each new right-side anchor is the eligible vertex farthest from every anchor
    chosen so far (mirror images included), and its partner is the eligible vertex
    nearest to its mirror image.
    """
    pairs, axis = split_anchor_count(count)
    if count == 1:
        empty = np.zeros(0, dtype=np.int64)
        return AnchorLayout(empty, empty.copy(), np.zeros(0, dtype=bool), empty.copy(), np.zeros((0, 3), np.float32))
    candidates = np.flatnonzero(eligible)
    if len(candidates) < count:
        raise ValueError(f"only {len(candidates)} eligible template vertices for {count} anchors")
    points = vertices[candidates]
    on_axis = np.abs(points[:, 0]) < axis_tolerance
    if not on_axis.any():
        on_axis = np.abs(points[:, 0]) <= np.abs(points[:, 0]).min()
    right = points[:, 0] > 3 * axis_tolerance  # pairs keep clear of the axis
    density = np.where(face[candidates], face_density, 1.0) if face is not None else np.ones(len(points))

    chosen: list[int] = []  # indices into candidates
    nearest = np.full(len(points), np.inf)

    def take(index: int) -> None:
        chosen.append(index)
        nonlocal nearest
        nearest = np.minimum(nearest, density * np.linalg.norm(points - points[index], axis=1))

    axis_ids = np.flatnonzero(on_axis)
    take(int(axis_ids[np.argmax(points[axis_ids, 2])]))
    for _ in range(axis - 1):
        take(int(axis_ids[np.argmax(nearest[axis_ids])]))
    mirror_tree = cKDTree(points)
    right_ids = np.flatnonzero(right)
    partners = []
    for _ in range(pairs):
        first = int(right_ids[np.argmax(nearest[right_ids])])
        take(first)
        mirror = int(mirror_tree.query(points[first] * np.array([-1.0, 1.0, 1.0]))[1])
        take(mirror)
        partners.append((len(chosen) - 2, len(chosen) - 1))

    vertex_ids = candidates[np.array(chosen)]
    partner = np.full(count, -1, dtype=np.int64)
    for first, second in partners:
        partner[first], partner[second] = second, first
    mirrored = np.zeros(count, dtype=bool)
    if symmetric:
        member = np.arange(count, dtype=np.int64)
        for first, second in partners:
            member[second] = member[first]
            mirrored[second] = True
        member = np.unique(member, return_inverse=True)[1].astype(np.int64)
    else:
        member = np.arange(count, dtype=np.int64)
    logger.info("anchors: %d (%d pairs, %d on the axis), %d member MLPs", count, pairs, axis, int(member.max()) + 1)
    return AnchorLayout(vertex_ids.astype(np.int64), member, mirrored, partner, vertices[vertex_ids].astype(np.float32))
