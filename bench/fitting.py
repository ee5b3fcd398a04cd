"""Benchmark NPHM fitting to one depth map on this machine (evaluation protocol's sizes).

Times the evaluate stage's NPHM path for one scan at the network sizes and settings of
``make repro-ict`` (identity: K = 39 symmetric, codes 64 + 40 x 32, members 4 x 128;
expression: code 32, 4 x 256; 5000 points of which each step sees a random 1000): the
identity fit plus marching cubes at 129^3 (a neutral scan), and one expression fit. The
identity fit runs twice in the same process, at the protocol's step count and at the
former protocol's 600 steps, so the two figures come from the same machine state.

The identity network is fitted to the synthetic head template first (a few hundred steps
of the training losses on its surface, zero code), so that the fit starts from a head and
marching cubes meshes a head-sized surface: meshing time grows with the surface's area,
and an untrained network's sphere is larger than a head. Fitting time depends only on
the sizes and the step counts. Points are on the template's front. Target: 15 s per
neutral scan.

    python -m bench.fitting --out bench/results/fitting.json [--identity-steps 200] \\
        [--baseline-identity-steps 600] [--expression-steps 300] [--batch-points 1000]
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from bench.identity_network import template_head
from nphm_core.evaluation.config import EvaluateFitParams
from nphm_core.evaluation.fit_neural import fit_expression, fit_identity
from nphm_core.models.anchors import choose_anchors
from nphm_core.models.config import PAPER_IDENTITY, ExpressionModelParams, IdentityModelParams
from nphm_core.models.expression_network import ExpressionNetwork
from nphm_core.models.identity_model import reconstruct
from nphm_core.models.identity_network import IdentityNetwork, sdf_with_gradient
from nphm_core.pipeline.atomic import write_json

logger = logging.getLogger("bench.fitting")

TARGET_SECONDS_NEUTRAL = 15.0
TEMPLATE_FIT_POINTS = 2000
"""Surface points per step of the template fit (as many again near it, a quarter in space)."""


def template_network(hidden: int, steps: int, seed: int = 0) -> tuple[IdentityNetwork, np.ndarray, trimesh.Trimesh]:
    """The protocol-sized identity network fitted to the synthetic head template.

    Adam (lr 1e-3) on the weights at zero code for ``steps`` steps of the identity
    training's surface, normal, eikonal and off-surface terms (weights 1, 0.1, 0.1, 0.1).

    Returns:
        The network (K = 39 symmetric anchors on the template, members 4 x ``hidden``,
        eval mode, parameters not requiring grad), the (2, 3) float32 lattice bounds
        (template box padded by 0.1, NPHM units) and the template's outer surface.
    """
    torch.manual_seed(seed)
    surface, outer, face = template_head()
    vertices = np.asarray(surface.vertices)
    anchors = choose_anchors(vertices, outer, 39, True, face=face)
    network = IdentityNetwork(
        IdentityModelParams(**{**PAPER_IDENTITY, "hidden": hidden}), anchors, vertices[anchors.vertex_ids]
    )
    samples, triangles = trimesh.sample.sample_surface(surface, 100 * TEMPLATE_FIT_POINTS, seed=seed)
    normals = torch.as_tensor(surface.face_normals[triangles], dtype=torch.float32)
    low, high = vertices.min(axis=0) - 0.1, vertices.max(axis=0) + 0.1
    rng = np.random.default_rng(seed)
    code = torch.zeros(1, network.code_dim)
    optimiser = torch.optim.Adam(network.parameters(), lr=1e-3)
    count = TEMPLATE_FIT_POINTS
    for _ in range(steps):
        rows = rng.choice(len(samples), count)
        near = samples[rows] + rng.normal(scale=0.01, size=(count, 3))
        space = rng.uniform(low, high, size=(count // 4, 3))
        points = torch.as_tensor(np.concatenate([samples[rows], near, space])[None], dtype=torch.float32)
        sdf, gradient = sdf_with_gradient(network, points, code)
        cosine = torch.nn.functional.cosine_similarity(gradient[0, :count], normals[rows], dim=-1)
        loss = (
            sdf[0, :count].abs().mean()
            + 0.1 * (1.0 - cosine).mean()
            + 0.1 * (gradient.norm(dim=-1) - 1.0).square().mean()
            + 0.1 * torch.exp(-100.0 * sdf[0, 2 * count :].abs()).mean()
        )
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    logger.info("template fit: %d steps, surface |sdf| %.4f units at the last", steps, float(sdf[0, :count].detach().abs().mean()))
    network.eval()
    for parameter in network.parameters():
        parameter.requires_grad_(False)
    return network, np.stack([low, high]).astype(np.float32), surface


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--identity-steps", type=int, default=200, help="the protocol's identity steps")
    parser.add_argument(
        "--baseline-identity-steps", type=int, default=600, help="the former protocol's identity steps, timed alongside"
    )
    parser.add_argument("--expression-steps", type=int, default=300)
    parser.add_argument("--points", type=int, default=5000)
    parser.add_argument("--batch-points", type=int, default=1000, help="points per step (0: all)")
    parser.add_argument("--hidden", type=int, default=128)
    parser.add_argument("--expression-hidden", type=int, default=256)
    parser.add_argument("--template-steps", type=int, default=150, help="steps fitting the network to the template")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    identity, bounds, surface = template_network(args.hidden, args.template_steps)
    torch.manual_seed(0)
    features = identity.identity_features(torch.zeros(1, identity.code_dim)).shape[1]
    expression = ExpressionNetwork(
        ExpressionModelParams(
            expression_dim=32, identity_dim=32, hidden=args.expression_hidden, layers=4, skip_layer=2
        ),
        features,
    )
    samples = np.asarray(trimesh.sample.sample_surface(surface, 4 * args.points, seed=0)[0])
    front = samples[samples[:, 2] > np.median(samples[:, 2])][: args.points]
    points = torch.as_tensor(front, dtype=torch.float32)

    def neutral_scan(steps: int) -> tuple[float, float, int]:
        params = EvaluateFitParams(identity_steps=steps, root_iterations=2, batch_points=args.batch_points)
        started = time.perf_counter()
        code = fit_identity(identity, points, torch.zeros(identity.code_dim), params).code
        fitted = time.perf_counter()
        mesh = reconstruct(identity, code, bounds, 129)
        return fitted - started, time.perf_counter() - fitted, int(len(mesh.faces))

    baseline_fit, baseline_mesh, _ = neutral_scan(args.baseline_identity_steps)
    identity_seconds, mesh_seconds, mesh_faces = neutral_scan(args.identity_steps)
    params = EvaluateFitParams(expression_steps=args.expression_steps, root_iterations=2, batch_points=args.batch_points)
    started = time.perf_counter()
    fit_expression(identity, torch.zeros(identity.code_dim), expression, points, torch.zeros(32), params)
    expression_seconds = time.perf_counter() - started
    neutral_seconds = identity_seconds + mesh_seconds
    results = {
        "benchmark": "NPHM fitting to one depth map (evaluate stage's path) at the protocol's sizes, "
        "identity network fitted to the template head",
        "identity_network": {"anchors": 39, "symmetric": True, "hidden": args.hidden, "global_dim": 64, "local_dim": 32},
        "template_fit_steps": args.template_steps,
        "expression_network": {"expression_dim": 32, "hidden": args.expression_hidden, "layers": 4, "untrained": True},
        "points": int(len(points)),
        "batch_points": args.batch_points or int(len(points)),
        "identity_steps": args.identity_steps,
        "expression_steps": args.expression_steps,
        "seconds_identity_fit": identity_seconds,
        "seconds_mesh_129": mesh_seconds,
        "seconds_neutral_scan": neutral_seconds,
        "mesh_faces_129": mesh_faces,
        "seconds_expression_scan": expression_seconds,
        "baseline": {
            "identity_steps": args.baseline_identity_steps,
            "seconds_identity_fit": baseline_fit,
            "seconds_mesh_129": baseline_mesh,
            "seconds_neutral_scan": baseline_fit + baseline_mesh,
        },
        "target_seconds_neutral_scan": TARGET_SECONDS_NEUTRAL,
        "target_met": bool(neutral_seconds <= TARGET_SECONDS_NEUTRAL),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": torch.get_num_threads()},
    }
    write_json(args.out, results)
    logger.info(
        "neutral scan %.1f s (fit %.1f + mesh %.1f; %d steps: %.1f s), expression scan %.1f s",
        neutral_seconds, identity_seconds, mesh_seconds, args.baseline_identity_steps,
        baseline_fit + baseline_mesh, expression_seconds,
    )


if __name__ == "__main__":
    main()
