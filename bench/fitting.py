"""Benchmark NPHM fitting to one depth map on this machine (evaluation protocol's sizes).

Times the evaluate stage's NPHM path for one scan at the network sizes and step counts
of ``make repro-ict`` (identity: K = 39 symmetric, codes 64 + 40 x 32, members 4 x 128;
expression: code 32, 4 x 256; 600 identity steps, 300 expression steps, 5000 points of
which each step sees a random 1000):
the identity fit plus marching cubes at 129^3, and one expression fit. The networks are
untrained (fitting time does not depend on what they learned, only on their size and
the step counts); points are on the synthetic head template's front. Target: under 60 s
per scan.

    python -m bench.fitting --out bench/results/fitting.json [--identity-steps 600] \
        [--expression-steps 300] [--batch-points 1000]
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
from nphm_core.core.atomic import write_json
from nphm_core.evaluation.config import EvaluateFitParams
from nphm_core.evaluation.fit_neural import fit_expression, fit_identity
from nphm_core.models.anchors import choose_anchors
from nphm_core.models.config import PAPER_IDENTITY, ExpressionModelParams, IdentityModelParams
from nphm_core.models.expression_network import ExpressionNetwork
from nphm_core.models.identity_network import IdentityNetwork
from nphm_core.models.train_identity import reconstruct

logger = logging.getLogger("bench.fitting")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--identity-steps", type=int, default=600)
    parser.add_argument("--expression-steps", type=int, default=300)
    parser.add_argument("--points", type=int, default=5000)
    parser.add_argument("--batch-points", type=int, default=1000, help="points per step (0: all)")
    parser.add_argument("--hidden", type=int, default=128)
    parser.add_argument("--expression-hidden", type=int, default=256)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.manual_seed(0)
    surface, outer, face = template_head()
    vertices = np.asarray(surface.vertices)
    anchors = choose_anchors(vertices, outer, 39, True, face=face)
    sizes = {**PAPER_IDENTITY, "hidden": args.hidden}
    identity = IdentityNetwork(IdentityModelParams(**sizes), anchors, vertices[anchors.vertex_ids])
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
    params = EvaluateFitParams(
        identity_steps=args.identity_steps,
        expression_steps=args.expression_steps,
        root_iterations=2,
        batch_points=args.batch_points,
    )
    bounds = np.stack([vertices.min(axis=0) - 0.1, vertices.max(axis=0) + 0.1]).astype(np.float32)

    started = time.perf_counter()
    code = fit_identity(identity, points, torch.zeros(identity.code_dim), params).code
    identity_seconds = time.perf_counter() - started
    mesh = reconstruct(identity, code, bounds, 129)
    mesh_seconds = time.perf_counter() - started - identity_seconds
    started = time.perf_counter()
    fit_expression(identity, code, expression, points, torch.zeros(32), params)
    expression_seconds = time.perf_counter() - started
    results = {
        "benchmark": "NPHM fitting to one depth map (evaluate stage's path), untrained networks at the protocol's sizes",
        "identity_network": {
            "anchors": 39,
            "symmetric": True,
            "hidden": args.hidden,
            "global_dim": 64,
            "local_dim": 32,
        },
        "expression_network": {"expression_dim": 32, "hidden": args.expression_hidden, "layers": 4},
        "points": int(len(points)),
        "batch_points": args.batch_points or int(len(points)),
        "identity_steps": args.identity_steps,
        "expression_steps": args.expression_steps,
        "seconds_identity_fit": identity_seconds,
        "seconds_mesh_129": mesh_seconds,
        "seconds_neutral_scan": identity_seconds + mesh_seconds,
        "seconds_expression_scan": expression_seconds,
        "mesh_vertices": int(len(mesh.vertices)),
        "target_seconds_per_scan": 60,
        "target_met": bool(identity_seconds + mesh_seconds < 60 and expression_seconds < 60),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": torch.get_num_threads()},
    }
    write_json(args.out, results)
    logger.info(
        "neutral scan %.1f s (fit %.1f + mesh %.1f), expression scan %.1f s",
        results["seconds_neutral_scan"],
        identity_seconds,
        mesh_seconds,
        expression_seconds,
    )


if __name__ == "__main__":
    main()
