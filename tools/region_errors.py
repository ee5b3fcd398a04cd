"""Split each method's whole-head error of a finished ``evaluate`` into the face, the rest
of what the depth map saw and what it did not (:mod:`nphm_core.evaluation.region_errors`),
per task, as JSON; NPHM's entry also gives the global member's blend share per region.

    python -m tools.region_errors --out reports/ict-protocol/region_errors.json [--root .] [--points 20000]

A tool, not a stage: it reads ``evaluate``'s outputs (the fitted meshes and codes, the
depth inputs) and the aligned scans, and changes nothing of them.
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
)
from nphm_core.geometry.surface_metrics import sample_surface
from nphm_core.models.config import identity_model_name
from nphm_core.models.identity_model import load_identity_model
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.layout import Layout, ScanId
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tools.region_errors", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root whose data/evaluate/ is finished")
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--points", type=int, default=20_000, help="scan surface samples per scan")
    parser.add_argument("--seed", type=int, default=0, help="seed of the samples")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    layout = Layout(args.root.resolve())
    if not layout.report("evaluate").exists():
        print(f"region_errors: {layout.report('evaluate')}: no evaluate report; run `dvc repro evaluate` first", file=sys.stderr)
        raise SystemExit(1)
    table = region_table(layout, args.points, args.seed)
    write_json(args.out, {"seen_distance_mm": SEEN_DISTANCE_MM, "points_per_scan": args.points, "tasks": table})
    logger.info("wrote %s", args.out)


if __name__ == "__main__":
    main()
