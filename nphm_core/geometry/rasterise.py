"""A mesh seen by one pinhole camera: every pixel centre's first hit by z-buffer
rasterisation, and the faces that can matter to a few pixels or a few small balls.

Ray casting a frame pays for a bounding-volume hierarchy over the whole mesh first (~3 s
at 3.3M faces on two cores, for a 0.1 s cast). Rasterising visits each triangle once and
tests only the pixel centres inside its screen box; a handful of rays (a face's landmarks)
needs a hierarchy over only the faces whose screen box holds their pixels (a few
thousand to ~100k of a 3.3M-face scan, by how far the rays or balls reach). Both
give the full ray cast's answer, up to float rounding and which of two triangles sharing
an edge a pixel centre on that edge reports.

Camera convention (OpenCV, as :mod:`nphm_core.scans.render`): ``x_cam = R x_world + t``,
pixel ``(u, v) = K x_cam / z``, (0, 0) the centre of the top-left pixel.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from nphm_core.geometry.raycast import MeshRaycaster, RayHits, closest_points

NEAR = 1e-9
"""A triangle with a corner this close to the camera plane (or behind it) is not drawn;
culling always keeps it (its screen box means nothing)."""


CHUNK_FACES = 1 << 18
"""Faces handled per pass: each pass's temporaries (a few MB) are reused from the heap,
where whole-mesh arrays would be fresh pages on every call."""


class _FaceCells(NamedTuple):
    """Each face's screen box as the flat indices of its four corners in a summed-area
    table, (F,) int32 each; whether the face is wholly in front of the camera, (F,) bool;
    its depth range, (F,) float64 each, camera frame, world units."""

    low_low: np.ndarray
    low_high: np.ndarray
    high_low: np.ndarray
    high_high: np.ndarray
    in_front: np.ndarray
    depth_min: np.ndarray
    depth_max: np.ndarray


class ScreenFaces:
    """A mesh's faces projected onto one camera's image.

    Args:
        vertices: (N, 3) positions, world frame, any unit.
        faces: (F, 3) int triangles.
        intrinsics: (3, 3) K, pixels.
        rotation, translation: (3, 3) and (3,), world -> camera.
        width, height: image size, px.
    """

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        intrinsics: np.ndarray,
        rotation: np.ndarray,
        translation: np.ndarray,
        width: int,
        height: int,
    ) -> None:
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces)
        self.intrinsics = np.asarray(intrinsics, dtype=np.float64)
        self.width, self.height = int(width), int(height)
        self.rotation = rotation = np.asarray(rotation, dtype=np.float64)
        self.translation = np.asarray(translation, dtype=np.float64)
        x, y, z = (np.ascontiguousarray(self.vertices[:, axis]) for axis in range(3))
        # Component-wise: numpy's (N, 3) @ (3, 3) is several times slower at 1.7M vertices.
        cam = [rotation[i, 0] * x + rotation[i, 1] * y + rotation[i, 2] * z + self.translation[i] for i in range(3)]
        self.depth = cam[2]
        safe = np.where(self.depth > NEAR, self.depth, 1.0)
        k = self.intrinsics
        self.u = (k[0, 0] * cam[0] + k[0, 1] * cam[1] + k[0, 2] * cam[2]) / safe
        self.v = (k[1, 0] * cam[0] + k[1, 1] * cam[1] + k[1, 2] * cam[2]) / safe
        self._cell_boxes: _FaceCells | None = None

    def _chunks(self):
        """(first face id, its three corner-id arrays) per pass of :data:`CHUNK_FACES` faces."""
        for start in range(0, len(self.faces), CHUNK_FACES):
            block = self.faces[start : start + CHUNK_FACES]
            yield start, [np.ascontiguousarray(block[:, i], dtype=np.int64) for i in range(3)]

    def _boxes(self, corners: list[np.ndarray]) -> tuple[np.ndarray, ...]:
        """Per face: its corners' u and v, its screen box and whether it is wholly in front."""
        us, vs = [self.u[c] for c in corners], [self.v[c] for c in corners]
        in_front = (self.depth[corners[0]] > NEAR) & (self.depth[corners[1]] > NEAR) & (self.depth[corners[2]] > NEAR)
        box = (
            np.minimum(np.minimum(us[0], us[1]), us[2]), np.minimum(np.minimum(vs[0], vs[1]), vs[2]),
            np.maximum(np.maximum(us[0], us[1]), us[2]), np.maximum(np.maximum(vs[0], vs[1]), vs[2]),
        )  # fmt: skip
        return us, vs, box, in_front

    def first_hits(self) -> RayHits:
        """The nearest triangle behind each pixel centre, row-major over the image.

        Returns:
            :class:`RayHits` of the H W pixel rays whose direction has unit optical-axis
            component: ``t`` is depth along the optical axis (inf where empty), ``bary``
            the hit's barycentric weights in world space (perspective-correct), ``normal``
            the unit geometric normal ``(v1 - v0) x (v2 - v0)``, world frame.
        """
        count = self.width * self.height
        best = np.full(count, np.inf)
        best_face = np.full(count, -1, dtype=np.int64)
        best_weights = np.zeros((count, 3))
        for start, corners in self._chunks():
            pixel, depth, weights, owner = self._hits_in(corners)
            # The nearest hit per pixel within the pass, then against the passes before.
            order = np.lexsort((depth, pixel))
            first = order[np.r_[True, pixel[order][1:] != pixel[order][:-1]]] if len(order) else order
            pixel, depth = pixel[first], depth[first]
            nearer = depth < best[pixel]
            target = pixel[nearer]
            best[target] = depth[nearer]
            best_face[target] = start + owner[first][nearer]
            best_weights[target] = weights[first][nearer]

        hit = np.flatnonzero(best_face >= 0)
        hits = RayHits(
            t=best.astype(np.float32),
            face=best_face,
            bary=best_weights.astype(np.float32),
            normal=np.zeros((count, 3), dtype=np.float32),
        )
        corner = [self.vertices[self.faces[best_face[hit], i]] for i in range(3)]
        cross = np.cross(corner[1] - corner[0], corner[2] - corner[0])
        hits.normal[hit] = cross / np.linalg.norm(cross, axis=1, keepdims=True)
        return hits

    def _hits_in(self, corners: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every (face, pixel centre inside it) of one pass: the pixel's flat index, the hit's
        depth, its (M, 3) world-space barycentric weights and the face's row in the pass."""
        us, vs, (u_min, v_min, u_max, v_max), in_front = self._boxes(corners)
        u_low = np.maximum(np.ceil(u_min), 0)
        u_span = np.minimum(np.floor(u_max), self.width - 1) - u_low + 1
        v_low = np.maximum(np.ceil(v_min), 0)
        v_span = np.minimum(np.floor(v_max), self.height - 1) - v_low + 1
        drawn = np.flatnonzero((u_span > 0) & (v_span > 0) & in_front)
        u_span = u_span[drawn].astype(np.int64)
        counts = u_span * v_span[drawn].astype(np.int64)

        # Every (triangle, pixel centre in its box) pair, without a Python loop.
        pair = np.repeat(np.arange(len(drawn)), counts)
        local = np.arange(len(pair)) - np.repeat(np.cumsum(counts) - counts, counts)
        owner = drawn[pair]
        u = u_low[owner] + local % u_span[pair]
        v = v_low[owner] + local // u_span[pair]

        (au, bu, cu), (av, bv, cv) = ([side[owner] for side in axis] for axis in (us, vs))
        area = (bu - au) * (cv - av) - (bv - av) * (cu - au)
        weights = [
            (cu - bu) * (v - bv) - (cv - bv) * (u - bu),
            (au - cu) * (v - cv) - (av - cv) * (u - cu),
            (bu - au) * (v - av) - (bv - av) * (u - au),
        ]
        sign = np.sign(area)
        inside = (area != 0) & (weights[0] * sign >= 0) & (weights[1] * sign >= 0) & (weights[2] * sign >= 0)
        owner, pixel = owner[inside], (v[inside] * self.width + u[inside]).astype(np.int64)
        # Perspective-correct: 1/z is affine in screen space, so interpolate it.
        inverse = np.stack([weights[i][inside] / area[inside] / self.depth[corners[i][owner]] for i in range(3)], axis=1)
        total = inverse.sum(axis=1)
        return pixel, 1.0 / total, inverse / total[:, None], owner

    def faces_over(self, boxes: np.ndarray) -> np.ndarray:
        """Ids of the faces whose screen box overlaps any of (M, 4) pixel boxes
        ``(u_low, v_low, u_high, v_high)``, and of every face not wholly in front of the
        camera. A ray from the camera centre through a pixel can only hit a face whose
        screen box holds that pixel."""
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        mask = np.zeros((self.height + 2, self.width + 2), dtype=np.int64)
        for u_low, v_low, u_high, v_high in np.rint(boxes).astype(np.int64):  # M boxes, M small
            mask[np.clip(v_low, -1, self.height) + 1 : np.clip(v_high, -1, self.height) + 2,
                 np.clip(u_low, -1, self.width) + 1 : np.clip(u_high, -1, self.width) + 2] = 1  # fmt: skip
        # Summed-area table with a zero first row and column: any box's count in 4 lookups.
        table = np.zeros((self.height + 3, self.width + 3), dtype=np.int64)
        table[1:, 1:] = mask.cumsum(axis=0).cumsum(axis=1)

        cells = self._cells()
        flat = table.ravel()
        covered = flat.take(cells.high_high) - flat.take(cells.low_high) - flat.take(cells.high_low) + flat.take(cells.low_low)
        return np.flatnonzero((covered > 0) | ~cells.in_front)

    def _cells(self) -> _FaceCells:
        """Each face's screen box as the flat indices of its four corners in a summed-area
        table (pixel + 1, clipped to one pixel outside the image; the high ends one past),
        whether it is wholly in front of the camera, and its depth range; computed once
        for every query of this view."""
        if self._cell_boxes is None:
            parts: list[list[np.ndarray]] = [[], [], [], [], [], [], []]
            for _, corners in self._chunks():
                _, _, (u_min, v_min, u_max, v_max), in_front = self._boxes(corners)
                depths = [self.depth[c] for c in corners]
                for part, value in zip(parts, (
                    _cell(np.floor(u_min), self.width), _cell(np.floor(v_min), self.height),
                    _cell(np.ceil(u_max), self.width) + 1, _cell(np.ceil(v_max), self.height) + 1, in_front,
                    np.minimum(np.minimum(depths[0], depths[1]), depths[2]),
                    np.maximum(np.maximum(depths[0], depths[1]), depths[2]),
                )):  # fmt: skip
                    part.append(value)
            u0, v0, u1, v1, in_front, depth_min, depth_max = (np.concatenate(part) for part in parts)
            row = np.int32(self.width + 3)
            # Flat indices of the box's four corners in the table (rows v, columns u).
            corners = [(v.astype(np.int32) * row + u) for v, u in ((v0, u0), (v0, u1), (v1, u0), (v1, u1))]
            self._cell_boxes = _FaceCells(*corners, in_front, depth_min, depth_max)
        return self._cell_boxes

    def raycaster_through(self, pixels: np.ndarray, margin_px: float = 1.0) -> MeshRaycaster:
        """A ray caster for rays from the camera centre through (N, 2) ``pixels`` only
        (NaN rows ignored): the faces whose screen box holds a pixel, ``margin_px`` grown."""
        pixels = np.asarray(pixels, dtype=np.float64)
        pixels = pixels[np.isfinite(pixels).all(axis=1)]
        boxes = np.concatenate([np.floor(pixels - margin_px), np.ceil(pixels + margin_px)], axis=1)
        return self._raycaster(self.faces_over(boxes))

    def raycaster_near(self, points: np.ndarray, radii: np.ndarray) -> MeshRaycaster:
        """A ray caster whose closest-point queries are exact for (N, 3) world ``points``
        whose surface lies within (N,) ``radii`` of them: the faces whose screen box meets
        the screen box of a ball."""
        points = np.asarray(points, dtype=np.float64)
        keep = np.isfinite(points).all(axis=1)
        points, radii = points[keep], np.asarray(radii, dtype=np.float64)[keep]
        cam = points @ self.rotation.T + self.translation
        near = cam[:, 2] - radii
        if len(points) and (near <= NEAR).any():
            return self._raycaster(np.arange(len(self.faces)))
        focal = self.intrinsics[[0, 1], [0, 1]]
        centre = cam[:, :2] / cam[:, 2:3] * focal + self.intrinsics[[0, 1], [2, 2]]
        # Any point of a ball of radius r at depth z projects within f (r + |xy| r / z) / (z - r)
        # of the centre's projection; a pixel more for rounding.
        reach = focal * (radii[:, None] + np.abs(cam[:, :2]) * radii[:, None] / cam[:, 2:3]) / near[:, None] + 1.0
        chosen = self.faces_over(np.concatenate([centre - reach, centre + reach], axis=1))
        # And within the balls' depths: a face reaching no ball's [z - r, z + r] meets no ball.
        cells = self._cells()
        start, end = _merged(near, cam[:, 2] + radii)
        slab = np.searchsorted(start, cells.depth_max[chosen], side="right") - 1
        meets_a_ball = (slab >= 0) & (cells.depth_min[chosen] <= end[np.maximum(slab, 0)])
        return self._raycaster(chosen[meets_a_ball | ~cells.in_front[chosen]])

    def closest_points(self, points: np.ndarray, bounds: np.ndarray, start_px: float = 4.0) -> np.ndarray:
        """The closest surface point of each of (N, 3) world ``points``, given (N,) upper
        bounds of their distances to the surface (a surface point known near each).

        Exact: each point is tried within a ball first ``start_px`` pixels' footprint wide,
        then twice as wide, up to its bound; an answer inside the ball tried is the
        closest, as every face that reaches into the ball took part. A few small scenes
        instead of one over the whole mesh, however far the bounds are.
        """
        points = np.asarray(points, dtype=np.float64)
        bounds = np.asarray(bounds, dtype=np.float64)
        depth = points @ self.rotation[2] + self.translation[2]
        radii = np.minimum(bounds, start_px * np.maximum(depth, NEAR) / self.intrinsics[0, 0])
        closest = np.full_like(points, np.nan)
        todo = np.flatnonzero(np.isfinite(points).all(axis=1))
        while len(todo):
            caster = self.raycaster_near(points[todo], radii[todo])
            if caster.face_count:
                found, distance, _ = closest_points(caster, points[todo])
            else:  # no face reaches any of the balls
                found, distance = np.full((len(todo), 3), np.nan), np.full(len(todo), np.inf)
            done = (distance <= radii[todo]) | (radii[todo] >= bounds[todo])
            closest[todo[done]] = found[done]
            todo = todo[~done]
            radii[todo] = np.minimum(2.0 * radii[todo], bounds[todo])
        return closest

    def _raycaster(self, face_ids: np.ndarray) -> MeshRaycaster:
        """A scene of only ``face_ids`` and their corners (ids reported as the mesh's)."""
        faces = self.faces[face_ids]
        used = np.zeros(len(self.vertices), dtype=bool)
        used[faces.ravel()] = True
        renumber = np.cumsum(used) - 1  # linear, where np.unique would sort every corner
        return MeshRaycaster(self.vertices[used], renumber[faces], face_ids=face_ids)


def _cell(value: np.ndarray, size: int) -> np.ndarray:
    """Pixel coordinates as int16 indices of a table with one cell of margin on each side."""
    return (np.clip(value, -1.0, size) + 1).astype(np.int16)


def _merged(start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The union of intervals [start_i, end_i] as sorted disjoint intervals."""
    order = np.argsort(start)
    start, end = start[order], np.maximum.accumulate(end[order])
    first = np.r_[True, start[1:] > end[:-1]]
    last = np.r_[first[1:], True]
    return start[first], end[last]
