"""Benchmark the front half of registration per scan at paper density (~1.5M vertices).

Times acquire (scanner simulation, for information), render, landmarks, backproject and
rigid_align on full-size synthetic scans with the same per-scan steps the stages run, in
one process, and writes the figures to a JSON file.

    python -m bench.frontend --out bench/results/frontend.json [--vertices 1500000] [--scans 2] [--source ict]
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

from nphm_core.core.atomic import write_json
from nphm_core.core.layout import Layout, ScanId
from nphm_core.core.render import RenderParams, cast_image, frontal_camera, render_scan
from nphm_core.core.scan_io import load_scan
from nphm_core.frontend.config import BackprojectParams, LandmarksParams, RigidAlignParams
from nphm_core.frontend.steps import (
    BackprojectStep,
    LandmarkStep,
    RenderStep,
    RigidAlignStep,
    write_landmark_calibration,
)
from nphm_core.geometry.raycast import MeshRaycaster
from nphm_core.sources.acquire import SimulatedAcquisition, build_template_model
from nphm_core.sources.config import DataParams, ScannerParams


def run(vertices: int, scans: int, source: str, workdir: Path) -> dict:
    layout = Layout(workdir)
    ict_path = str(Path(__file__).resolve().parents[1] / DataParams().ict_path)
    data = DataParams(source=source, subjects=scans, expressions=["neutral_open"], ict_path=ict_path, scanner=ScannerParams(vertices=vertices))
    build_template_model(data, workdir, seed=0).save(layout.template_model())
    steps = {
        "acquire": SimulatedAcquisition(layout, data, seed=0),
        "render": RenderStep(layout, RenderParams()),
        "landmarks": LandmarkStep(layout, LandmarksParams(), RenderParams()),
        "backproject": BackprojectStep(layout, BackprojectParams(), "mm", write_landmark_calibration(layout, LandmarksParams(), RenderParams(), seed=0)),
        "rigid_align": RigidAlignStep(layout, RigidAlignParams()),
    }
    seconds: dict[str, list[float]] = {name: [] for name in steps}
    sizes = []
    for subject in range(scans):
        scan_id = ScanId(f"{subject:03d}", "neutral_open")
        for name, step in steps.items():
            start = time.perf_counter()
            step(scan_id)
            seconds[name].append(time.perf_counter() - start)
        sizes.append(len(load_scan(layout.scan_mesh(scan_id)).vertices))
    render_split = _render_split(layout, scan_id)
    return {
        "benchmark": "frontend per scan",
        "source": source,
        "scan_vertices_mean": float(np.mean(sizes)),
        "scans": scans,
        "seconds_per_scan": {name: float(np.median(values)) for name, values in seconds.items()},
        "seconds_all": seconds,
        "render_split_seconds": render_split,
        "front_half_seconds_per_scan": float(sum(np.median(seconds[n]) for n in ("render", "landmarks", "backproject", "rigid_align"))),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "note": "median over scans; stage times include reading and writing artifacts; landmarks on the first scan include loading MediaPipe",
    }


def _render_split(layout: Layout, scan_id: ScanId) -> dict:
    """Where a render's time goes: reading the PLY, building the ray-casting scene, one frame."""
    start = time.perf_counter()
    scan = load_scan(layout.scan_mesh(scan_id))
    loaded = time.perf_counter()
    camera = frontal_camera(scan.vertices, RenderParams())
    raycaster = MeshRaycaster(scan.vertices, scan.faces)
    cast_image(raycaster, camera)
    built = time.perf_counter()
    render_scan(scan, camera, RenderParams().shading, raycaster)
    framed = time.perf_counter()
    return {"load_ply": loaded - start, "scene_build_and_first_cast": built - loaded, "frame_after_build": framed - built}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("bench/results/frontend.json"))
    parser.add_argument("--vertices", type=int, default=1_500_000)
    parser.add_argument("--scans", type=int, default=2)
    parser.add_argument("--source", choices=["synthetic", "ict"], default="synthetic")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="nphm-bench-") as workdir:
        results = run(args.vertices, args.scans, args.source, Path(workdir))
    write_json(args.out, results)
    print(json.dumps(results["seconds_per_scan"], indent=2))


if __name__ == "__main__":
    main()
