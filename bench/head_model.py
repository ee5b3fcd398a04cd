"""Benchmark the model as a tool on this machine: meshing through ``HeadModel.mesh`` at
128 and 256 points per axis (coarse to fine), and sampling codes.

Uses the project's trained NPHM (``data/train_identity``, after ``make repro``) when it is
there: meshing time depends on how much surface the SDF has, so a trained head is what
counts. Without one it says so in the JSON and uses the protocol-sized untrained network
of ``bench.fitting`` on the template's anchors. Target: meshing at 256 in 10 s or less.

    python -m bench.head_model --out bench/results/head_model.json [--root .]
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

from bench.identity_network import template_head
from nphm_core.api import HeadModel
from nphm_core.core.atomic import write_json
from nphm_core.core.errors import ParamsError
from nphm_core.models.anchors import choose_anchors
from nphm_core.models.config import PAPER_IDENTITY, IdentityModelParams
from nphm_core.models.identity_network import IdentityNetwork

logger = logging.getLogger("bench.head_model")

TARGET_SECONDS_256 = 10.0


def untrained_model() -> HeadModel:
    """The protocol-sized identity network, untrained, on the template head's anchors."""
    torch.manual_seed(0)
    surface, outer, face = template_head()
    vertices = np.asarray(surface.vertices)
    anchors = choose_anchors(vertices, outer, 39, True, face=face)
    network = IdentityNetwork(IdentityModelParams(**{**PAPER_IDENTITY, "hidden": 128}), anchors, vertices[anchors.vertex_ids])
    codes = torch.randn(8, network.code_dim) * 0.05
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    return HeadModel(network, codes, [f"{i:03d}" for i in range(8)], np.stack([low - 0.05, high + 0.05]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project whose trained model to use")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        model, source = HeadModel.from_project(args.root, "nphm"), "the project's trained nphm model"
    except ParamsError as error:
        logger.warning("%s; timing an untrained network instead", error)
        model, source = untrained_model(), "an untrained network at the protocol's sizes (no trained model found)"
    code = model.identity_codes.mean(dim=0)
    timings, faces = {}, {}
    for resolution in (128, 256):
        started = time.perf_counter()
        mesh = model.mesh(code, resolution=resolution)
        timings[f"seconds_mesh_{resolution}"] = time.perf_counter() - started
        faces[f"faces_{resolution}"] = len(mesh.faces)
        logger.info("mesh at %d: %.2f s, %d faces", resolution, timings[f"seconds_mesh_{resolution}"], len(mesh.faces))
    started = time.perf_counter()
    model.sample_identity(1000, seed=0)
    result = {
        "benchmark": "HeadModel.mesh at 128 and 256 points per axis (coarse to fine), mean training code",
        "model": source,
        **timings,
        **faces,
        "seconds_sample_1000_codes": time.perf_counter() - started,
        "target_seconds_mesh_256": TARGET_SECONDS_256,
        "target_met": timings["seconds_mesh_256"] <= TARGET_SECONDS_256,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": torch.get_num_threads()},
    }
    write_json(args.out, result)
    logger.info("%s", result)


if __name__ == "__main__":
    main()
