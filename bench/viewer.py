"""Benchmark the offline 3D page: writing one with a 300k-face coloured mesh, its size, and
how long headless chromium takes from opening it (file://) to the first drawn frame.

The mesh is the synthetic head's template subdivided past 300k faces and decimated back to
the viewer's budget (``nphm_core.scans.viewer.MAX_FACES``) as every page does. Loading is
timed by the wall clock around Playwright's ``goto`` and the page's ready flag (set after
the first frame), in fresh pages of one browser; the median is the figure, and the first
load (the browser's own start-up work included) is kept beside it.

    python -m bench.viewer --out bench/results/viewer.json
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from nphm_core.pipeline.atomic import write_json
from nphm_core.scans.viewer import MAX_FACES, Layer, Panel, write_viewer
from nphm_core.sources.synthetic_head import build_synthetic_head_model

_LOG = logging.getLogger("bench.viewer")
TARGET_SECONDS = 2.0


def head_mesh() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V, 3) vertices, (F, 3) faces (> MAX_FACES) and (V, 3) uint8 colours of the template head."""
    model = build_synthetic_head_model(seed=0)
    mesh = trimesh.Trimesh(model.v_template, model.faces, process=False)
    while len(mesh.faces) <= MAX_FACES:
        mesh = mesh.subdivide()
    vertices = np.asarray(mesh.vertices)
    colours = (np.clip((vertices - vertices.min(0)) / np.ptp(vertices, axis=0), 0, 1) * 255).astype(np.uint8)
    return vertices, np.asarray(mesh.faces), colours


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--repeats", type=int, default=5, help="fresh pages opened one after the other in one browser")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("bench.viewer: no chromium on this machine (make test installs it)")
    from playwright.sync_api import sync_playwright

    vertices, faces, colours = head_mesh()
    with tempfile.TemporaryDirectory() as folder:
        page_path = Path(folder) / "head.html"
        began = time.perf_counter()
        write_viewer(page_path, "head", [Panel("head", [Layer("head", vertices, faces, colours)])])
        write_seconds = time.perf_counter() - began
        loads = []
        with sync_playwright() as driver:
            browser = driver.chromium.launch(
                executable_path=chromium, args=["--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader"]
            )
            for _ in range(args.repeats):
                page = browser.new_page(viewport={"width": 1000, "height": 700})
                began = time.perf_counter()
                page.goto(page_path.as_uri())
                page.wait_for_function("document.body.dataset.ready !== undefined", timeout=120000)
                loads.append(time.perf_counter() - began)
                page.close()
            browser.close()
        size = page_path.stat().st_size
    result = {
        "benchmark": "offline 3D page with a 300k-face coloured mesh",
        "input_faces": int(len(faces)),
        "page_faces": MAX_FACES,
        "page_megabytes": size / 1e6,
        "write_seconds": write_seconds,
        "load_seconds_median": statistics.median(loads),
        "load_seconds_first": loads[0],
        "load_seconds_all": loads,
        "target": f"first frame within {TARGET_SECONDS:g} s in headless chromium",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
    }
    write_json(args.out, result)
    _LOG.info("page %.1f MB, written in %.2f s, first frame after %.2f s (median)", size / 1e6, write_seconds, result["load_seconds_median"])


if __name__ == "__main__":
    main()
