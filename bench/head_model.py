"""Benchmark the model as a tool on this machine: meshing through ``HeadModel.mesh`` at
128 and 256 points per axis (coarse to fine), and sampling codes.

Times two models in one run: the protocol-sized identity network (members 4 x 128, codes
64 + 40 x 32) fitted to the synthetic head template (``bench.fitting.template_network``),
and the project's trained NPHM (``data/train_identity``, after ``make repro``) when it is
there. Meshing time grows with the surface's area, so both are heads. Target: meshing at
256 in 10 s or less.

    python -m bench.head_model --out bench/results/head_model.json [--root .]
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import time
from pathlib import Path

import torch

from bench.fitting import template_network
from nphm_core.api import HeadModel
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.errors import ParamsError

logger = logging.getLogger("bench.head_model")

TARGET_SECONDS_256 = 10.0


def protocol_model(template_steps: int) -> HeadModel:
    """The protocol-sized network fitted to the template head, as a model of 8 codes near zero."""
    network, bounds, _ = template_network(128, template_steps)
    codes = torch.randn(8, network.code_dim, generator=torch.Generator().manual_seed(0)) * 0.01
    return HeadModel(network, codes, [f"{i:03d}" for i in range(8)], bounds)


def time_meshing(model: HeadModel) -> dict:
    """Seconds and faces of meshing the mean training code at 128 and 256."""
    code = model.identity_codes.mean(dim=0)
    timings: dict = {}
    for resolution in (128, 256):
        started = time.perf_counter()
        mesh = model.mesh(code, resolution=resolution)
        timings[f"seconds_mesh_{resolution}"] = time.perf_counter() - started
        timings[f"faces_{resolution}"] = len(mesh.faces)
        logger.info("mesh at %d: %.2f s, %d faces", resolution, timings[f"seconds_mesh_{resolution}"], len(mesh.faces))
    started = time.perf_counter()
    model.sample_identity(1000, seed=0)
    timings["seconds_sample_1000_codes"] = time.perf_counter() - started
    timings["target_met"] = timings["seconds_mesh_256"] <= TARGET_SECONDS_256
    return timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project whose trained model to time as well")
    parser.add_argument("--template-steps", type=int, default=150, help="steps fitting the protocol network to the template")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    models = {"protocol_sizes_template_head": time_meshing(protocol_model(args.template_steps))}
    try:
        models["project_nphm"] = time_meshing(HeadModel.from_project(args.root, "nphm"))
    except ParamsError as error:
        logger.warning("%s; timing the protocol-sized network alone", error)
        models["project_nphm"] = {"error": str(error)}
    result = {
        "benchmark": "HeadModel.mesh at 128 and 256 points per axis (coarse to fine), mean code",
        "models": models,
        "target_seconds_mesh_256": TARGET_SECONDS_256,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": torch.get_num_threads()},
    }
    write_json(args.out, result)
    logger.info("%s", result)


if __name__ == "__main__":
    main()
