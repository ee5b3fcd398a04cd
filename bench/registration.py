"""Benchmark registration: flame_fit per subject of 23 scans, arap_refine per scan.

Builds one synthetic subject with all 23 expressions through the front-half steps, then
times the joint FLAME fit of the subject and the ARAP refinement of a few of its scans (the
upsampled template's size is reported), on this machine, and writes JSON.

    python -m bench.registration --out bench/results/registration.json [--source ict]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from nphm_core.frontend.config import BackprojectParams, LandmarksParams, RigidAlignParams
from nphm_core.frontend.steps import (
    BackprojectStep,
    LandmarkStep,
    RenderStep,
    RigidAlignStep,
    write_landmark_calibration,
)
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.registration.arap_refine import ArapRefineStep, registration_topology
from nphm_core.registration.config import ArapRefineParams, FlameFitParams
from nphm_core.registration.flame_fit import FlameFitStep
from nphm_core.scans.morphable import template_model
from nphm_core.scans.render import RenderParams
from nphm_core.sources.acquire import SimulatedAcquisition, build_template_model
from nphm_core.sources.config import DataParams
from nphm_core.sources.expressions import EXPRESSIONS


def run(source: str, arap_scans: int, workdir: Path) -> dict:
    layout = Layout(workdir)
    ict_path = str(Path(__file__).resolve().parents[1] / DataParams().ict_path)
    data = DataParams(source=source, subjects=1, expressions=list(EXPRESSIONS), ict_path=ict_path)
    build_template_model(data, workdir, seed=0).save(layout.template_model())
    front = [
        SimulatedAcquisition(layout, data, seed=0),
        RenderStep(layout, RenderParams()),
        LandmarkStep(layout, LandmarksParams(), RenderParams()),
        BackprojectStep(layout, BackprojectParams(), "mm", write_landmark_calibration(layout, LandmarksParams(), RenderParams(), seed=0)),
        RigidAlignStep(layout, RigidAlignParams()),
    ]
    scans = [ScanId("000", name) for name in EXPRESSIONS]
    for scan_id in scans:
        for step in front:
            step(scan_id)
    threads = os.cpu_count() or 1
    start = time.perf_counter()
    fitted = FlameFitStep(layout, FlameFitParams(), {"000": tuple(EXPRESSIONS)}, seed=0, threads=threads)(SubjectId("000"))
    flame_seconds = time.perf_counter() - start
    arap_params = ArapRefineParams()
    arap_seconds = []
    for scan_id in scans[:arap_scans]:
        start = time.perf_counter()
        ArapRefineStep(layout, arap_params, seed=0, threads=threads)(scan_id)
        arap_seconds.append(time.perf_counter() - start)
    topology = registration_topology(template_model(layout), arap_params.subdivisions)
    return {
        "benchmark": "registration",
        "source": source,
        "flame_fit_seconds_per_subject": flame_seconds,
        "flame_fit_scans": len(scans),
        "flame_fit_final_losses": {k: v for k, v in fitted.items() if k not in ("scans",)},
        "arap_refine_seconds_per_scan": float(np.median(arap_seconds)),
        "arap_refine_seconds_all": arap_seconds,
        "registration_vertices": int(len(topology.face_mask)),
        "registration_face_vertices": int(topology.face_mask.sum()),
        "targets": {"flame_fit_seconds_per_subject": 60, "arap_refine_seconds_per_scan": 30},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("bench/results/registration.json"))
    parser.add_argument("--source", choices=["synthetic", "ict"], default="synthetic")
    parser.add_argument("--arap-scans", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="nphm-bench-") as workdir:
        results = run(args.source, args.arap_scans, Path(workdir))
    write_json(args.out, results)
    print(json.dumps({k: results[k] for k in ("flame_fit_seconds_per_subject", "arap_refine_seconds_per_scan", "registration_vertices")}, indent=2))


if __name__ == "__main__":
    main()
