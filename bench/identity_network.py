"""Benchmark the identity network's sparse evaluation against the dense (reference) one.

At the paper's size (K = 39 symmetric anchors on the synthetic head template, codes
64 + 40 x 32, members 4 x 200 with a skip at layer 2), times one training-style step per
path, forward + the backward of an eikonal loss:

    sdf, grad = <path>(network, points, codes)
    loss = |sdf|.mean() + ((|grad| - 1)^2).mean();  loss.backward()

for three paths: ``sparse`` (what training runs: the explicit gradient of
``IdentityNetwork.sdf_and_gradient``, one first-order backward), ``sparse_autograd``
(the previous sparse path: autograd's gradient of the sparse forward and a double
backward) and ``dense`` (every member everywhere, autograd; the reference's way).

on B subjects x N points (80 % near the outer head surface, N(0, 0.01) around
area-uniform surface samples; 20 % uniform in the padded bounding box), median over
repeats after a warm-up, the paths interleaved in one process with torch using all
cores. Reports points/s, the speedups, the mean active members per point, the largest
sparse-dense differences of sdf and gradient and those between the two sparse paths
(sdf, gradient, and the loss's gradients to the weights and codes), for two code scales (the reference's
initialisation N(0, 0.1 / sqrt(D)) and N(0, 0.1), closer to trained codes), and a sweep
of the sparse threshold.

    python -m bench.identity_network --out bench/results/identity_network.json \
        [--subjects 4] [--points 2000] [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT, NPHM_UNITS_PER_METRE
from nphm_core.models.anchors import choose_anchors
from nphm_core.models.config import PAPER_IDENTITY, IdentityModelParams
from nphm_core.models.identity_network import IdentityNetwork, autograd_sdf_with_gradient, sdf_with_gradient
from nphm_core.pipeline.atomic import write_json
from nphm_core.scans.morphable import Region
from nphm_core.sources.synthetic_head import build_synthetic_head_model

THRESHOLD_SWEEP = (1e-3, 1e-4, 1e-5, 1e-6)
SURFACE_SHARE = 0.8
SURFACE_NOISE = 0.01  # NPHM units, the reference's near-surface offset
BOX_PADDING = 0.1  # NPHM units


def template_head() -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray]:
    """Outer surface of the synthetic head template (NPHM units), and its eligible and face vertices."""
    model = build_synthetic_head_model(seed=0, num_shape=1)
    vertices = model.v_template * NPHM_UNITS_PER_METRE
    outer = np.isin(model.vertex_regions, [Region.FACE, Region.HEAD])
    face = model.vertex_regions == Region.FACE
    outer_faces = model.faces[outer[model.faces].all(axis=1)]
    return trimesh.Trimesh(vertices, outer_faces, process=False), outer, face


def sample_points(surface: trimesh.Trimesh, subjects: int, count: int, seed: int) -> torch.Tensor:
    """(B, N, 3) float32 training-style points around the head, canonical frame, NPHM units."""
    rng = np.random.default_rng(seed)
    near_count = round(SURFACE_SHARE * count)
    low, high = surface.bounds[0] - BOX_PADDING, surface.bounds[1] + BOX_PADDING
    batches = []
    for subject in range(subjects):
        near, _ = trimesh.sample.sample_surface(surface, near_count, seed=seed + subject)
        near = near + rng.normal(scale=SURFACE_NOISE, size=near.shape)
        box = rng.uniform(low, high, size=(count - near_count, 3))
        batches.append(np.concatenate([near, box]))
    return torch.from_numpy(np.stack(batches)).float()


PATHS = ("sparse", "sparse_autograd", "dense")


def eikonal_step(
    network: IdentityNetwork, points: torch.Tensor, codes: torch.Tensor, path: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward and backward of one step's loss on ``path`` (gradients to weights and codes); sdf and gradient."""
    network.zero_grad(set_to_none=True)
    codes.grad = None
    if path == "sparse":
        sdf, gradient = sdf_with_gradient(network, points, codes, create_graph=True)
    else:
        sdf, gradient = autograd_sdf_with_gradient(network, points, codes, create_graph=True, dense=path == "dense")
    loss = sdf.abs().mean() + (gradient.norm(dim=-1) - 1.0).square().mean()
    loss.backward()
    return sdf.detach(), gradient.detach()


def training_step(network: IdentityNetwork, points: torch.Tensor, codes: torch.Tensor, path: str) -> float:
    """Seconds for one ``eikonal_step``."""
    start = time.perf_counter()
    eikonal_step(network, points, codes, path)
    return time.perf_counter() - start


def compare_sparse_paths(network: IdentityNetwork, points: torch.Tensor, codes: torch.Tensor) -> dict:
    """Largest differences between the explicit and the autograd sparse paths: sdf, gradient and loss gradients."""
    results = {}
    for path in ("sparse", "sparse_autograd"):
        sdf, gradient = eikonal_step(network, points, codes, path)
        grads = [parameter.grad.clone() for parameter in network.parameters() if parameter.grad is not None]
        results[path] = (sdf, gradient, grads, codes.grad.clone())
    (sdf, gradient, grads, code_grad), (old_sdf, old_gradient, old_grads, old_code_grad) = results.values()
    relative = [float((new - old).abs().max() / old.abs().max()) for new, old in zip(grads, old_grads) if old.any()]
    return {
        "max_abs_sdf_difference": float((sdf - old_sdf).abs().max()),
        "max_gradient_difference": float((gradient - old_gradient).norm(dim=-1).max()),
        "max_relative_weight_gradient_difference": max(relative),
        "max_relative_code_gradient_difference": float((code_grad - old_code_grad).abs().max() / old_code_grad.abs().max()),
    }


def compare_paths(
    network: IdentityNetwork, points: torch.Tensor, codes: torch.Tensor, reference: tuple | None = None
) -> tuple[dict, tuple]:
    """Largest sparse-dense differences of sdf (NPHM units) and gradient, and the active members."""
    if reference is None:
        dense = sdf_with_gradient(network, points, codes.detach(), create_graph=False, dense=True)
        reference = tuple(value.detach() for value in dense)
    dense_sdf, dense_gradient = reference
    sparse_sdf, sparse_gradient = sdf_with_gradient(network, points, codes.detach(), create_graph=False)
    active = network.active_members(points, codes.detach()).double()
    sdf_error = float((sparse_sdf.detach() - dense_sdf).abs().max())
    return {
        "mean_active_members_per_point": float(active.mean()),
        "pair_ratio_dense_over_sparse": (network.anchor_count + 1) / float(active.mean()),
        "mean_active_members_near_surface": float(active[:, : round(SURFACE_SHARE * points.shape[1])].mean()),
        "max_active_members": int(active.max()),
        "max_abs_sdf_difference": sdf_error,
        "max_abs_sdf_difference_mm": sdf_error * MM_PER_CANONICAL_UNIT,
        "max_abs_sdf_dense": float(dense_sdf.abs().max()),
        "max_gradient_difference": float((sparse_gradient - dense_gradient).norm(dim=-1).max()),
        "max_gradient_angle_deg": float(_angles_deg(sparse_gradient, dense_gradient).max()),
    }, reference


def _angles_deg(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """Angles between gradients, float64 atan2 (arccos of a float32 cosine resolves only ~0.02 deg)."""
    first, second = first.double(), second.double()
    return torch.rad2deg(torch.atan2(torch.linalg.cross(first, second).norm(dim=-1), (first * second).sum(dim=-1)))


def time_paths(network: IdentityNetwork, points: torch.Tensor, codes: torch.Tensor, repeats: int) -> dict:
    """Median step seconds of every path, interleaved so load changes hit them alike."""
    for path in PATHS:
        training_step(network, points, codes, path)  # warm-up
    seconds = {path: [] for path in PATHS}
    for _ in range(repeats):
        for path in PATHS:
            seconds[path].append(training_step(network, points, codes, path))
    point_count = points.shape[0] * points.shape[1]
    median = {name: statistics.median(values) for name, values in seconds.items()}
    return {
        "seconds_per_step": median,
        "seconds_all": seconds,
        "points_per_second": {name: point_count / value for name, value in median.items()},
        "speedup": median["dense"] / median["sparse"],
        "speedup_over_sparse_autograd": median["sparse_autograd"] / median["sparse"],
    }


def run(subjects: int, point_count: int, repeats: int, seed: int) -> dict:
    torch.manual_seed(seed)
    surface, eligible, face = template_head()
    layout = choose_anchors(surface.vertices, eligible, 39, True, face=face)
    config = IdentityModelParams(**PAPER_IDENTITY)
    network = IdentityNetwork(config, layout, layout.template_positions)
    points = sample_points(surface, subjects, point_count, seed)
    generator = torch.Generator().manual_seed(seed)
    code_scales = {"reference_init": 0.1 / np.sqrt(network.code_dim), "trained_like": 0.1}
    results = {}
    for name, scale in code_scales.items():
        codes = (scale * torch.randn(subjects, network.code_dim, generator=generator)).requires_grad_(True)
        comparison, reference = compare_paths(network, points, codes)
        timing = time_paths(network, points, codes, repeats)
        sweep = []
        for threshold in THRESHOLD_SWEEP:
            variant_config = config.model_copy(update={"sparse_threshold": threshold})
            variant = IdentityNetwork(variant_config, layout, layout.template_positions)
            variant.load_state_dict(network.state_dict())
            variant_seconds = statistics.median(training_step(variant, points, codes, "sparse") for _ in range(repeats))
            variant_comparison, _ = compare_paths(variant, points, codes, reference)
            sweep.append(
                {"sparse_threshold": threshold, "sparse_seconds_per_step": variant_seconds, **variant_comparison}
            )
        explicit_vs_autograd = compare_sparse_paths(network, points, codes)
        results[name] = {
            "code_std": float(scale), **timing, **comparison,
            "sparse_vs_sparse_autograd": explicit_vs_autograd, "threshold_sweep": sweep,
        }
    return {
        "benchmark": "identity network, forward + backward of an eikonal loss per step: sparse (explicit gradient), "
        "sparse_autograd (double backward, the previous path) and dense",
        "template": "synthetic head (seed 0), outer surface (face + head regions), NPHM units",
        "anchors": layout.count,
        "member_mlps": network.member_count,
        "symmetric": layout.symmetric,
        "config": config.model_dump(mode="json"),
        "sparse_threshold": config.sparse_threshold,
        "subjects": subjects,
        "points_per_subject": point_count,
        "point_mix": (
            f"{SURFACE_SHARE:.0%} surface + N(0, {SURFACE_NOISE}), "
            f"rest uniform in the bounding box padded by {BOX_PADDING}"
        ),
        "repeats": repeats,
        "torch_threads": torch.get_num_threads(),
        "results": results,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
        "note": (
            "median step seconds after one warm-up, the paths interleaved; differences are over all points "
            "of the batch, gradients as vector norm and angle. The speedup exceeds the pair ratio: dense works on "
            "(K + 1) x B N-row tensors (256 MB activations at the defaults), sparse on per-member chunks of a few MB; "
            "on the 2-core benchmark machine batched products ran at ~110 GFLOPS against ~165 for per-member ones, "
            "Softplus at 0.32 against 0.46 G elements/s."
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("bench/results/identity_network.json"))
    parser.add_argument("--subjects", type=int, default=4)
    parser.add_argument("--points", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(os.cpu_count())
    results = run(args.subjects, args.points, args.repeats, args.seed)
    write_json(args.out, results)
    keys = ("points_per_second", "speedup", "speedup_over_sparse_autograd", "mean_active_members_per_point")
    keys += ("max_abs_sdf_difference", "max_gradient_difference", "sparse_vs_sparse_autograd")
    summary = {name: {key: values[key] for key in keys} for name, values in results["results"].items()}
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
