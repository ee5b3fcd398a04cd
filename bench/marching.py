"""Benchmark dense vs coarse-to-fine marching cubes on a head-shaped SDF.

The SDF is the exact signed distance to the synthetic head's surface (the template of
:func:`nphm_core.sources.synthetic_head.build_synthetic_head_model` without the eyeballs,
a closed mesh), scaled by 4 from metres so the head spans about x in [-0.35, 0.35],
y in [-0.64, 0.55], z in [-0.61, 0.32] like an NPHM head, from open3d's ray-casting
scene. Both extractions run on the same lattice; the JSON holds the evaluation counts,
wall seconds and whether the two meshes are identical.

    python -m bench.marching --out bench/results/marching.json [--resolution 257] [--coarse-resolution 33]

Resolution counts lattice points per axis, bounds included. The reference NPHM code's
256 becomes 257 here: coarse-to-fine needs resolution - 1 = (coarse_resolution - 1) * 2**levels.
"""
from __future__ import annotations

import argparse
import logging
import os
import platform
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from nphm_core.models.marching import ExtractedMesh, extract_mesh, extract_mesh_dense
from nphm_core.pipeline.atomic import write_json
from nphm_core.scans.morphable import Region
from nphm_core.sources.synthetic_head import build_synthetic_head_model

_LOG = logging.getLogger("bench.marching")

# Metres to NPHM-like units, and a lattice box with about 0.1 of margin around the head.
HEAD_SCALE = 4.0
BOUNDS_MIN = (-0.45, -0.75, -0.75)
BOUNDS_MAX = (0.45, 0.65, 0.45)
# Inside/outside by a majority vote of ray parities along generic directions: open3d's
# own signed distance casts along fixed directions that graze the edges of the flat neck
# cap from lattice points, flipping the sign of a few dozen points (a non-Lipschitz field).
SIGN_RAY_DIRECTIONS = np.array([[0.5773, 0.6193, 0.5323], [-0.4176, 0.8014, -0.4282], [0.2591, -0.3567, 0.8975]])


def head_surface() -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices in NPHM-like units and (F, 3) int64 faces of the closed head."""
    model = build_synthetic_head_model(seed=0, num_shape=1)
    head_faces = model.faces[(model.vertex_regions != Region.EYE)[model.faces].all(axis=1)]
    used, faces = np.unique(head_faces, return_inverse=True)
    return model.v_template[used] * HEAD_SCALE, faces.reshape(-1, 3).astype(np.int64)


def signed_distance_function(vertices: np.ndarray, faces: np.ndarray):
    """An SdfFunction: (N, 3) float32 points -> (N,) float32 signed distance, negative inside."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))

    directions = (SIGN_RAY_DIRECTIONS / np.linalg.norm(SIGN_RAY_DIRECTIONS, axis=1, keepdims=True)).astype(np.float32)

    def sdf(points: np.ndarray) -> np.ndarray:
        distance = scene.compute_distance(o3d.core.Tensor(points)).numpy()
        odd_votes = np.zeros(len(points), dtype=np.int64)
        for direction in directions:
            rays = np.concatenate([points, np.broadcast_to(direction, points.shape)], axis=1)
            odd_votes += scene.count_intersections(o3d.core.Tensor(rays)).numpy() % 2
        return np.where(2 * odd_votes > len(directions), -distance, distance)

    return sdf


def _timed(extract, *args, **kwargs) -> tuple[ExtractedMesh, float]:
    start = time.perf_counter()
    mesh = extract(*args, **kwargs)
    return mesh, time.perf_counter() - start


def run(resolution: int, coarse_resolution: int, lipschitz: float) -> dict:
    start = time.perf_counter()
    vertices, faces = head_surface()
    sdf = signed_distance_function(vertices, faces)
    setup_seconds = time.perf_counter() - start
    dense, dense_seconds = _timed(extract_mesh_dense, sdf, BOUNDS_MIN, BOUNDS_MAX, resolution)
    refined, refined_seconds = _timed(
        extract_mesh, sdf, BOUNDS_MIN, BOUNDS_MAX, resolution, coarse_resolution=coarse_resolution, lipschitz=lipschitz
    )
    same_shape = dense.vertices.shape == refined.vertices.shape and dense.faces.shape == refined.faces.shape
    identical = (
        same_shape and np.array_equal(dense.vertices, refined.vertices) and np.array_equal(dense.faces, refined.faces)
    )
    ratio = dense.evaluations / refined.evaluations
    return {
        "benchmark": "marching cubes dense vs coarse-to-fine",
        "sdf": "open3d signed distance to the synthetic head surface (no eyeballs), metres x 4",
        "head_mesh": {"vertices": len(vertices), "faces": len(faces)},
        "bounds_min": list(BOUNDS_MIN),
        "bounds_max": list(BOUNDS_MAX),
        "resolution": resolution,
        "resolution_note": "lattice points per axis; the reference's 256 is 257 here because coarse-to-fine needs "
        "resolution - 1 = (coarse_resolution - 1) * 2**levels",
        "coarse_resolution": coarse_resolution,
        "lipschitz": lipschitz,
        "evaluations_dense": dense.evaluations,
        "evaluations_coarse_to_fine": refined.evaluations,
        "evaluation_ratio": ratio,
        "seconds_dense": dense_seconds,
        "seconds_coarse_to_fine": refined_seconds,
        "speedup": dense_seconds / refined_seconds,
        "setup_seconds": setup_seconds,
        "mesh_vertices": len(dense.vertices),
        "mesh_faces": len(dense.faces),
        "meshes_identical": bool(identical),
        "max_vertex_difference": float(np.abs(dense.vertices - refined.vertices).max()) if same_shape else None,
        "target": "at least 5x fewer evaluations than dense with the same mesh",
        "target_met": bool(identical and ratio >= 5.0),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "note": "wall seconds of whole extractions (SDF evaluation, refinement bookkeeping, marching cubes); "
        "setup builds the head model and the ray-casting scene",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("bench/results/marching.json"))
    parser.add_argument("--resolution", type=int, default=257)
    parser.add_argument("--coarse-resolution", type=int, default=33)
    parser.add_argument("--lipschitz", type=float, default=1.5)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    results = run(args.resolution, args.coarse_resolution, args.lipschitz)
    write_json(args.out, results)
    _LOG.info(
        "%d^3: dense %d evaluations in %.1f s, coarse-to-fine %d in %.1f s (%.1fx fewer), identical meshes: %s -> %s",
        results["resolution"], results["evaluations_dense"], results["seconds_dense"],
        results["evaluations_coarse_to_fine"], results["seconds_coarse_to_fine"], results["evaluation_ratio"],
        results["meshes_identical"], args.out,
    )


if __name__ == "__main__":
    main()
