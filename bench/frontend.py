"""Benchmark the front half of registration per scan at paper density (~1.5M vertices).

Times acquire (scanner simulation, for information), render, landmarks, backproject and
rigid_align on full-size synthetic scans with the same per-scan steps the stages run, in
one process, and writes the figures to a JSON file. In the same run it times the previous
path of render and backproject (a ray-casting scene over the whole scan in each) and
measures how far the landmarks it gives are from the current path's.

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

from nphm_core.frontend.config import BackprojectParams, LandmarksParams, RigidAlignParams
from nphm_core.frontend.steps import (
    BackprojectStep,
    LandmarkStep,
    RenderStep,
    RigidAlignStep,
    read_lifted,
    write_landmark_calibration,
)
from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.scans.render import Camera, Render, RenderParams, frame_hits, frontal_camera, render_scan
from nphm_core.scans.scan_io import Scan, load_scan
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
    previous_steps = {
        "previous_render": _WholeScanRender(layout, steps["render"].params),
        "previous_backproject": _WholeScanBackproject(layout, BackprojectParams(), "mm", steps["backproject"].calibration),
    }
    seconds: dict[str, list[float]] = {name: [] for name in [*steps, *previous_steps]}
    sizes, landmark_shift_mm = [], []
    for subject in range(scans):
        scan_id = ScanId(f"{subject:03d}", "neutral_open")
        for name, step in steps.items():
            start = time.perf_counter()
            step(scan_id)
            seconds[name].append(time.perf_counter() - start)
        current = read_lifted(layout, scan_id)[0]
        for name, step in previous_steps.items():
            start = time.perf_counter()
            step(scan_id)
            seconds[name].append(time.perf_counter() - start)
        steps["landmarks"](scan_id)  # detect again on the previous path's render
        previous_steps["previous_backproject"](scan_id)
        landmark_shift_mm.append(float(np.nanmax(np.linalg.norm(read_lifted(layout, scan_id)[0] - current, axis=1))))
        sizes.append(len(load_scan(layout.scan_mesh(scan_id)).vertices))
    render_split = _render_split(layout, scan_id)
    median = {name: float(np.median(values)) for name, values in seconds.items()}
    previous = ("previous_render", "landmarks", "previous_backproject", "rigid_align")
    return {
        "benchmark": "frontend per scan",
        "source": source,
        "scan_vertices_mean": float(np.mean(sizes)),
        "scans": scans,
        "seconds_per_scan": median,
        "seconds_all": seconds,
        "render_split_seconds": render_split,
        "front_half_seconds_per_scan": sum(median[n] for n in ("render", "landmarks", "backproject", "rigid_align")),
        "previous_front_half_seconds_per_scan": sum(median[n] for n in previous),
        "landmark_shift_from_previous_path_mm_max": max(landmark_shift_mm),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "note": "median over scans; stage times include reading and writing artifacts; landmarks on the first scan "
        "include loading MediaPipe; previous_*: the same step with a ray-casting scene over the whole scan; the "
        "landmark shift: the 3D landmarks (scan units, mm) of the previous render and backproject against the current",
    }


class _WholeScanRender(RenderStep):
    """The render step as it was: a ray-casting scene over the whole scan for its frame."""

    def image(self, scan: Scan, camera: Camera) -> Render:
        return render_scan(scan, camera, self.params.shading, MeshRaycaster(scan.vertices, scan.faces), key_light_deg=self.params.key_light_deg)


class _WholeScanBackproject(BackprojectStep):
    """The backproject step as it was: a ray-casting scene over the whole scan for its
    landmark rays and their calibrated closest points."""

    def surfaces(self, scan: Scan, camera: Camera, pixels: np.ndarray):
        raycaster = MeshRaycaster(scan.vertices, scan.faces)
        return raycaster, lambda points, bounds: closest_points(raycaster, points)[0]


def _render_split(layout: Layout, scan_id: ScanId) -> dict:
    """Where a render's time goes: reading the PLY, building the ray-casting scene, one frame."""
    start = time.perf_counter()
    scan = load_scan(layout.scan_mesh(scan_id))
    loaded = time.perf_counter()
    camera = frontal_camera(scan.vertices, RenderParams())
    raycaster = MeshRaycaster(scan.vertices, scan.faces)
    frame_hits(scan.vertices, scan.faces, camera, raycaster)
    built = time.perf_counter()
    render_scan(scan, camera, RenderParams().shading, raycaster, key_light_deg=RenderParams().key_light_deg)
    framed = time.perf_counter()
    frame_hits(scan.vertices, scan.faces, camera)
    rasterised = time.perf_counter()
    return {
        "load_ply": loaded - start, "scene_build_and_first_cast": built - loaded, "frame_after_build": framed - built,
        "rasterised_frame": rasterised - framed,
    }  # fmt: skip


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
