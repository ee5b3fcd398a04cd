"""Measure whether NPHM's unseen back of the head follows the training people: refit the
identity of each held-out neutral scan of a finished project with the code confined near
the span of the training codes, and compare with ``evaluate``'s own fit.

``evaluate`` fits z = [z_glob, z_1..z_K, z_0] to a frontal depth map with every part pulled
towards zero (:func:`~nphm_core.evaluation.fit_neural.identity_regulariser`). The local
codes of anchors the depth map never sees (the back, the top of the head) get no data, so
they stay at the regulariser's choice whatever the face says. The variant here fits

    z = mu + B alpha + r,   B = V S / sqrt(n - 1)   (the training codes' principal axes),
    loss = mean_i |SDF(x_i; z)| + lambda_span ||alpha||^2 + lambda_residual ||r||^2,

so that a code moves mostly along directions the training people span, in which the
back's local codes vary with the face's. Same depth points, steps, learning-rate schedule
and points per step as ``evaluate.fit``. Reported per variant: face and whole-head
L1-Chamfer (mm, the stage's own comparison) and the scan's distance to the fit in the face,
the rest seen and the unseen rest (:mod:`nphm_core.evaluation.region_errors`).

    python -m tools.code_prior --root PROJECT --out code_prior.json [--span 1e-3] [--residual 1.0]
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from nphm_core.evaluation.config import EvaluateParams
from nphm_core.evaluation.evaluate import Reconstruction, compare, registration_topology, scan_truth
from nphm_core.evaluation.metrics import evaluation_rows
from nphm_core.evaluation.region_errors import region_distances, scan_regions
from nphm_core.models.identity_model import load_identity_model, reconstruct
from nphm_core.models.identity_network import IdentityNetwork
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.params import load_params_file, parse_section
from nphm_core.pipeline.runner import read_report
from nphm_core.scans.canonical import load_canonical_scan

logger = logging.getLogger("tools.code_prior")


def span_basis(codes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The training codes' mean (D,) and principal axes scaled to one standard deviation
    (D, n - 1), from (n, D) codes."""
    mean = codes.mean(dim=0)
    _, singular, axes = torch.linalg.svd(codes - mean, full_matrices=False)
    keep = singular > singular.max() * 1e-6
    return mean, (axes[keep].T * singular[keep]) / (len(codes) - 1) ** 0.5


def fit_in_span(
    network: IdentityNetwork,
    points: torch.Tensor,
    mean: torch.Tensor,
    basis: torch.Tensor,
    evaluate: EvaluateParams,
    span_weight: float,
    residual_weight: float,
    seed: int,
) -> torch.Tensor:
    """(D,) identity code mu + B alpha + r fitted to (N, 3) canonical points (module docstring)."""
    fit = evaluate.fit
    alpha = torch.zeros(basis.shape[1], requires_grad=True)
    residual = torch.zeros(len(mean), requires_grad=True)
    optimiser = torch.optim.Adam([alpha, residual], lr=fit.learning_rate)
    generator = torch.Generator().manual_seed(seed)
    halvings = [int(fraction * fit.identity_steps) for fraction in fit.halve_at]
    for step in range(fit.identity_steps):
        for group in optimiser.param_groups:
            group["lr"] = fit.learning_rate * 0.5 ** sum(step >= at for at in halvings)
        rows = torch.randperm(len(points), generator=generator)[: fit.batch_points]
        code = mean + basis @ alpha + residual
        loss = network(points[rows][None], code[None]).abs().mean()
        loss = loss + span_weight * alpha.square().sum() + residual_weight * residual.square().sum()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return (mean + basis @ alpha + residual).detach()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tools.code_prior", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, required=True, help="a project whose evaluate stage has run")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--span", type=float, nargs="+", default=[1e-3], help="lambda_span values to try")
    parser.add_argument("--residual", type=float, default=1.0, help="lambda_residual")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    layout = Layout(args.root.resolve())
    params = load_params_file(layout.root / "params.yaml")
    evaluate = parse_section(params, "evaluate", EvaluateParams)
    identity = load_identity_model(layout, "nphm")
    for parameter in identity.network.parameters():
        parameter.requires_grad_(False)
    mean, basis = span_basis(identity.codes)
    topology = registration_topology(layout)
    rows = evaluation_rows(read_report(layout, "evaluate"))["identity"]["nphm"]
    results: dict[str, list[dict]] = {}
    for row in rows:
        scan_id = ScanId.parse(row["scan"])
        scan = load_canonical_scan(layout, scan_id)
        rng = np.random.default_rng(0)
        truth = scan_truth(layout, scan_id, scan, evaluate.metric_points, rng)
        regions = scan_regions(layout, scan_id, truth.samples.points, topology["face_mask"])
        variants = {"evaluate": torch.tensor(json.loads(layout.evaluation_codes(scan_id, "nphm").read_text())["identity"])}
        points = torch.as_tensor(np.load(layout.evaluation_input(scan_id))["points"], dtype=torch.float32)
        for weight in args.span:
            started = time.perf_counter()
            variants[f"span_{weight:g}"] = fit_in_span(identity.network, points, mean, basis, evaluate, weight, args.residual, 0)
            logger.info("%s: span %g fitted in %.1f s", scan_id, weight, time.perf_counter() - started)
        for name, code in variants.items():
            mesh = reconstruct(identity.network, code, identity.bounds, evaluate.mesh_resolution)
            reconstruction = Reconstruction(mesh.vertices, mesh.faces, None, 0.0, {})
            metrics = compare(reconstruction, truth, topology["face_mask"], evaluate.metric_points, 0, scan_id, "nphm")
            distances = region_distances(truth.samples.points, regions, mesh.vertices, mesh.faces)
            results.setdefault(name, []).append(
                {
                    "scan": str(scan_id),
                    "face_chamfer_mm": metrics["face"]["chamfer_l1_mm"],
                    "head_chamfer_mm": metrics["head"]["chamfer_l1_mm"],
                    **{f"{region}_distance_mm": value for region, value in distances.items()},
                }
            )
            logger.info("%s %s: face %.3f head %.3f mm %s", scan_id, name, metrics["face"]["chamfer_l1_mm"], metrics["head"]["chamfer_l1_mm"], distances)
    summary = {name: {key: float(np.mean([r[key] for r in entries])) for key in entries[0] if key != "scan"} for name, entries in results.items()}
    write_json(args.out, {"root": str(layout.root), "residual_weight": args.residual, "summary": summary, "scans": results})
    logger.info("summary: %s", summary)


if __name__ == "__main__":
    main()
