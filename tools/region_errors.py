"""Split each method's whole-head error of a finished ``evaluate`` into the face, the rest
of what the depth map saw and what it did not (:mod:`nphm_core.evaluation.region_errors`),
per task, as JSON; NPHM's entry also gives the global member's blend share per region.

    python -m tools.region_errors --out reports/ict-protocol/region_errors.json [--root .] [--points 20000]
    python -m tools.region_errors --training --out training_errors.json   # the training people

With ``--training`` it splits the training reconstructions' error instead (each identity
model's ``reconstructions/`` against the training scans): in the face and the rest of the
head, each way (scan to model: what the model misses; model to scan: surface the scan does
not have), which tells a model that cannot represent the head from one that its fit to a
depth map leaves wrong.

A tool, not a stage: it reads ``evaluate``'s or the training stages' outputs and the
aligned scans, and changes nothing of them.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch

from nphm_core.evaluation.evaluate import registration_topology
from nphm_core.evaluation.metrics import evaluation_rows
from nphm_core.evaluation.region_errors import (
    REGIONS,
    SEEN_DISTANCE_MM,
    global_member_share,
    region_distances,
    scan_regions,
    two_way_distances,
)
from nphm_core.geometry.regions import region_masks
from nphm_core.geometry.surface_metrics import sample_surface
from nphm_core.models.config import identity_model_name
from nphm_core.models.identity_model import load_identity_model
from nphm_core.models.sample_sdf import SubjectSamples
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.pipeline.runner import read_report
from nphm_core.scans.canonical import load_canonical_scan
from nphm_core.scans.scan_io import load_scan

logger = logging.getLogger("tools.region_errors")

LOCAL_MODELS = ("nphm",)
"""Methods whose identity network has local members (the global member's share means something)."""


def region_table(layout: Layout, points: int, seed: int) -> dict:
    """{task: {"fraction": {region: share of the scans' head samples}, "methods": {method:
    {"mm": {region: mean}, "global_share": {region: mean} (NPHM), "scans": n}}}}, means
    over the held-out scans each method fitted."""
    rows = evaluation_rows(read_report(layout, "evaluate"))
    topology = registration_topology(layout)
    networks = {model: load_identity_model(layout, identity_model_name(model)).network for model in LOCAL_MODELS}
    per_scan: dict[tuple[str, str], list[dict]] = {}
    fractions: dict[str, list[dict]] = {}
    scans = sorted({(task, row["scan"]) for task, methods in rows.items() for fitted in methods.values() for row in fitted})
    for task, name in scans:
        scan_id = ScanId.parse(name)
        scan = load_canonical_scan(layout, scan_id)
        samples = sample_surface(scan.vertices, scan.faces, points, np.random.default_rng([seed, len(per_scan)])).points
        regions = scan_regions(layout, scan_id, samples, topology["face_mask"])
        fractions.setdefault(task, []).append({region: float(regions[region].mean()) for region in REGIONS})
        for method, fitted in rows[task].items():
            if not any(row["scan"] == name and "error" not in row for row in fitted):
                continue
            mesh = load_scan(layout.evaluation_mesh(scan_id, method))
            entry = {"mm": region_distances(samples, regions, mesh.vertices, mesh.faces)}
            if method in networks:
                code = torch.tensor(json.loads(layout.evaluation_codes(scan_id, method).read_text())["identity"])
                entry["global_share"] = global_member_share(networks[method], code, samples, regions)
            per_scan.setdefault((task, method), []).append(entry)
        logger.info("%s: regions of %d samples: %s", name, points, {r: int(m.sum()) for r, m in regions.items()})
    def mean(entries: list[dict]) -> dict[str, float]:
        return {region: float(np.nanmean([entry[region] for entry in entries])) for region in REGIONS}

    table = {task: {"fraction": mean(entries), "methods": {}} for task, entries in fractions.items()}
    for (task, method), entries in per_scan.items():
        summary = {part: mean([entry[part] for entry in entries]) for part in ("mm", "global_share") if part in entries[0]}
        table[task]["methods"][method] = {**summary, "scans": len(entries)}
    return table


TRAINING_MODELS = ("nphm", "npm")
"""Identity models whose training reconstructions ``--training`` splits."""


def training_table(layout: Layout, points: int, seed: int) -> dict:
    """{model: {"mm": {region: {"scan_to_model", "model_to_scan"}}, "global_share":
    {region: mean} (NPHM), "subjects": n}}, means over the training subjects, regions the
    face and the rest of the head (:func:`~nphm_core.geometry.regions.region_masks`)."""
    topology = registration_topology(layout)
    table = {}
    for model in TRAINING_MODELS:
        try:
            identity = load_identity_model(layout, identity_model_name(model))
        except (OSError, LookupError) as error:
            logger.warning("%s: no trained identity model (%s); skipped", model, error)
            continue
        entries = []
        for index, subject in enumerate(identity.subjects):
            canonical = SubjectSamples(layout, SubjectId(subject)).manifest["canonical_expression"]
            scan = load_canonical_scan(layout, ScanId(subject, canonical))
            registration = load_scan(layout.registration(ScanId(subject, canonical))).vertices
            mesh = load_scan(layout.reconstruction(model, SubjectId(subject)))
            rng = np.random.default_rng([seed, index])
            scan_points = sample_surface(scan.vertices, scan.faces, points, rng).points
            model_points = sample_surface(mesh.vertices, mesh.faces, points, rng).points
            regions = [_face_and_rest(p, registration, topology["face_mask"]) for p in (scan_points, model_points)]
            entry = {"mm": two_way_distances(scan_points, regions[0], model_points, regions[1])}
            if model in LOCAL_MODELS:
                entry["global_share"] = global_member_share(identity.network, identity.codes[index], scan_points, regions[0])
            entries.append(entry)
            logger.info("%s %s: %s", model, subject, entry["mm"])
        table[model] = {
            "mm": {
                region: {side: float(np.nanmean([e["mm"][region][side] for e in entries])) for side in ("scan_to_model", "model_to_scan")}
                for region in TRAINING_REGIONS
            },
            **({"global_share": {r: float(np.nanmean([e["global_share"][r] for e in entries])) for r in TRAINING_REGIONS}} if model in LOCAL_MODELS else {}),
            "subjects": len(entries),
        }
    return table


TRAINING_REGIONS = ("face", "rest")
"""The head region split for training people (no depth map: nothing is unseen)."""


def _face_and_rest(points: np.ndarray, registration: np.ndarray, face_mask: np.ndarray) -> dict[str, np.ndarray]:
    masks = region_masks(points, registration, face_mask)
    return {"face": masks["face"], "rest": masks["head"] & ~masks["face"]}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tools.region_errors", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root: data/evaluate/ finished, or with --training the training stages")
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--points", type=int, default=20_000, help="scan surface samples per scan")
    parser.add_argument("--seed", type=int, default=0, help="seed of the samples")
    parser.add_argument("--training", action="store_true", help="split the training reconstructions' error instead of evaluate's")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    layout = Layout(args.root.resolve())
    if args.training:
        write_json(args.out, {"points_per_scan": args.points, "training": training_table(layout, args.points, args.seed)})
        logger.info("wrote %s", args.out)
        return
    if not layout.report("evaluate").exists():
        print(f"region_errors: {layout.report('evaluate')}: no evaluate report; run `dvc repro evaluate` first", file=sys.stderr)
        raise SystemExit(1)
    table = region_table(layout, args.points, args.seed)
    write_json(args.out, {"seen_distance_mm": SEEN_DISTANCE_MM, "points_per_scan": args.points, "tasks": table})
    logger.info("wrote %s", args.out)


if __name__ == "__main__":
    main()
