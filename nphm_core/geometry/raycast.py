"""Ray casting against a triangle mesh with open3d's RaycastingScene (Embree)."""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class RayHits:
    """Result of casting N rays.

    Attributes:
        t: (N,) float32 ray parameter of the first hit (inf where the ray missed); with a
            unit direction this is a distance, with a direction of unit optical-axis
            component it is depth.
        face: (N,) int64 hit triangle id, -1 where missed.
        bary: (N, 3) float32 barycentric weights of the hit in that triangle.
        normal: (N, 3) float32 geometric normal of the hit triangle.
    """

    t: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    normal: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)


class MeshRaycaster:
    """Build once per mesh, then cast millions of rays per second.

    Building the Embree scene (lazily, at the first cast) costs ~1.5-2 s at 3M faces on two
    cores; a 640 x 640 frame then takes ~0.1 s.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, face_ids: np.ndarray | None = None) -> None:
        """``face_ids``: (F,) the id each of ``faces`` has in a larger mesh (a culled part of
        it), reported in place of its row; default its row."""
        # Imported here: open3d takes ~2 s to import (its plotting stack with it), which
        # every stage process paid at start although most of them never cast a ray.
        import open3d as o3d

        self._face_ids = None if face_ids is None else np.asarray(face_ids, dtype=np.int64)
        self.face_count = len(faces)
        self._tensor = o3d.core.Tensor
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            self._tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
            self._tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
        )

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """Cast (N, 3) rays; origins and directions in the mesh's frame."""
        rays = np.concatenate([np.broadcast_to(origins, directions.shape), directions], axis=1)
        result = self._scene.cast_rays(self._tensor(np.ascontiguousarray(rays, dtype=np.float32)))
        t = result["t_hit"].numpy()
        hit = np.isfinite(t)
        face = np.full(len(t), -1, dtype=np.int64)
        face[hit] = self.face_id(result["primitive_ids"].numpy()[hit])
        uv = result["primitive_uvs"].numpy()
        bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        return RayHits(t=t, face=face, bary=bary, normal=result["primitive_normals"].numpy())

    def face_id(self, rows: np.ndarray) -> np.ndarray:
        """The mesh's face ids of the scene's (N,) triangle rows."""
        rows = rows.astype(np.int64)
        return rows if self._face_ids is None else self._face_ids[rows]


def closest_points(raycaster: MeshRaycaster, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface point of each of (N, 3) ``points``: (N, 3) positions, (N,) distances,
    (N,) triangle ids."""
    result = raycaster._scene.compute_closest_points(raycaster._tensor(np.ascontiguousarray(points, dtype=np.float32)))
    closest = result["points"].numpy().astype(np.float64)
    return closest, np.linalg.norm(closest - points, axis=1), raycaster.face_id(result["primitive_ids"].numpy())


def visible_vertices(
    raycaster: MeshRaycaster,
    vertices: np.ndarray,
    normals: np.ndarray,
    camera_centres: np.ndarray,
    max_incidence_deg: float,
    tolerance: float,
) -> np.ndarray:
    """Which vertices at least one camera sees, unoccluded and not at a grazing angle.

    Args:
        raycaster: the mesh the vertices belong to.
        vertices: (N, 3) positions; normals: (N, 3) unit outward normals.
        camera_centres: (C, 3) camera positions, same frame.
        max_incidence_deg: a vertex seen at a larger angle to its normal does not count.
        tolerance: a hit this close (same units) before the vertex counts as the vertex.

    Returns:
        (N,) bool.
    """
    seen = np.zeros(len(vertices), dtype=bool)
    cos_limit = np.cos(np.deg2rad(max_incidence_deg))
    for centre in camera_centres:
        offsets = vertices - centre
        distance = np.linalg.norm(offsets, axis=1)
        directions = offsets / distance[:, None]
        facing = -(directions * normals).sum(axis=1) > cos_limit
        candidates = np.flatnonzero(facing & ~seen)
        if candidates.size == 0:
            continue
        hits = raycaster.cast(np.broadcast_to(centre, (candidates.size, 3)), directions[candidates])
        seen[candidates[hits.t >= distance[candidates] - tolerance]] = True
    return seen
