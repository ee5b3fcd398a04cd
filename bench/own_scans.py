"""Benchmark the folder source on scans as users bring them: the same synthetic scans
turned, in other axes and units, without or with false colours, with the room around
them and with loose vertices, each its own subject, through
``acquire`` .. ``arap_refine`` with the project's params and ``data.scan_units: auto``.

A first project simulates the scans (the synthetic source, ``--subjects`` subjects, the
neutral expression); the second reads them as a folder, with no ground truth. Reported
per case and scan: whether the face was found, on which view, what ``acquire`` dropped,
the figures from the scan alone (FLAME-fit scan to model, registration scan to
registration) and, from the first project's truth moved by the case's own transform, the
back-projected landmarks' distance to the true ones (median of the 48 used, mm), as
detected and on the template's landmark convention (``template_``: what the registration
fits).

    python -m bench.own_scans --out bench/results/own_scans.json [--subjects 2] [--work DIR]

A rig's interior is not among the cases: the simulated scans are open at the neck and
have holes, so a shell inside them is seen from outside (and kept, as a scanner would see
it); ICT-FaceKit's own OBJ files, whose teeth and eyes sit in closed sockets, show that
case (docs/data.md, "Your own scans").
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh
import yaml
from scipy.spatial.transform import Rotation

from nphm_core.frontend.steps import read_lifted
from nphm_core.geometry.normals import vertex_normals
from nphm_core.geometry.units import MM_PER_UNIT
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.stage_metrics import read_truth
from nphm_core.registration.metrics import scan_quality
from nphm_core.scans.morphable import LANDMARKS_USED
from nphm_core.scans.scan_io import Scan, load_scan, save_scan

logger = logging.getLogger("bench.own_scans")

REPO = Path(__file__).resolve().parents[1]
STAGES = ("acquire", "render", "landmarks", "backproject", "rigid_align", "flame_fit", "arap_refine")


Moved = tuple[Scan, Callable[[np.ndarray], np.ndarray]]
"""A case's scan and the map it applied to the scan's points (for its true landmarks)."""


def _unmoved(scan: Scan) -> Moved:
    return scan, lambda points: points


def _turned(scan: Scan, rotation: np.ndarray) -> Moved:
    centre = scan.vertices.mean(axis=0)

    def move(points: np.ndarray) -> np.ndarray:
        return (points - centre) @ rotation.T

    return Scan(move(scan.vertices), scan.faces, scan.vertex_colors), move


def _scaled(scan: Scan, scale: float) -> Moved:
    return Scan(scan.vertices * scale, scan.faces, scan.vertex_colors), lambda points: points * scale


def _with(scan: Scan, extra: list[trimesh.Trimesh], loose: np.ndarray | None = None) -> Scan:
    """``scan`` with other meshes (grey) and loose vertices appended."""
    vertices, faces, colours = [scan.vertices], [scan.faces], [scan.vertex_colors]
    count = len(scan.vertices)
    for mesh in extra:
        vertices.append(np.asarray(mesh.vertices))
        faces.append(np.asarray(mesh.faces) + count)
        colours.append(np.full((len(mesh.vertices), 3), 128, np.uint8))
        count += len(mesh.vertices)
    if loose is not None:
        vertices.append(loose)
        colours.append(np.full((len(loose), 3), 128, np.uint8))
    return Scan(np.concatenate(vertices), np.concatenate(faces), np.concatenate(colours))


def _room(scan: Scan) -> Scan:
    low = scan.vertices.min(axis=0)
    floor = trimesh.creation.box(extents=(2000.0, 10.0, 2000.0))
    floor.apply_translation([0.0, low[1] - 1300.0, 0.0])
    ball = trimesh.creation.icosphere(subdivisions=3, radius=150.0)
    ball.apply_translation([1200.0, 0.0, 0.0])
    return _with(scan, [floor, ball])


def _false_colours(scan: Scan) -> Scan:
    normals = vertex_normals(scan.vertices, scan.faces)
    return Scan(scan.vertices, scan.faces, ((normals * 0.5 + 0.5) * 255).astype(np.uint8))


CASES: dict[str, Callable[[Scan], Moved]] = {
    "as_scanned": _unmoved,
    "turned_70deg": lambda s: _turned(s, Rotation.from_euler("y", 70.0, degrees=True).as_matrix()),
    "turned_between_axes": lambda s: _turned(s, Rotation.from_euler("yx", [45.0, 30.0], degrees=True).as_matrix()),
    "z_up_face_to_minus_y": lambda s: _turned(s, np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])),
    "metres": lambda s: _scaled(s, 1e-3),
    "no_colours": lambda s: _unmoved(Scan(s.vertices, s.faces)),
    "false_colours": lambda s: _unmoved(_false_colours(s)),
    "in_a_room": lambda s: _unmoved(_room(s)),
    "loose_vertices": lambda s: _unmoved(_with(s, [], np.random.default_rng(0).uniform(-5000.0, 5000.0, (5000, 3)))),
}
"""case -> what it does to a scan (mm, +y up, the face towards +z, colours)."""


def run_stages(root: Path) -> None:
    for stage in STAGES:
        command = [sys.executable, "-m", f"stages.{stage}", "--root", str(root), "--params", str(root / "params.yaml")]
        result = subprocess.run(command, cwd=REPO, capture_output=True, text=True)
        if result.returncode != 0 and stage == "acquire":
            raise RuntimeError(f"{root}: {stage} failed: {' '.join(result.stderr.split()[-40:])}")


def project(root: Path, data: dict) -> dict:
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["data"].update(data)
    params["sample_sdf"]["canonical_expression"] = 0
    root.mkdir(parents=True, exist_ok=True)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    return params


def read_reports(layout: Layout) -> tuple[dict[str, str], dict[str, dict]]:
    """Each failed item's first failure (``stage: reason``) and each scan's acquire values."""
    failures: dict[str, str] = {}
    for stage in STAGES:
        if layout.report(stage).exists():
            for record in json.loads(layout.report(stage).read_text())["items"]:
                if record["status"] == "failed":
                    failures.setdefault(record["item"], f"{stage}: {record['reason']}")
    acquired = {r["item"]: r.get("values", {}) for r in json.loads(layout.report("acquire").read_text())["items"]}
    return failures, acquired


def scan_figures(
    layout: Layout, scan_id: ScanId, truth: np.ndarray, subdivisions: int, failures: dict[str, str], acquired: dict[str, dict]
) -> dict:
    """One folder scan's outcome; ``truth``: (68, 3) true landmarks in its own frame and units."""
    figures = {"dropped": {k: v for k, v in acquired.get(str(scan_id), {}).items() if k.endswith("_dropped")}}
    if str(scan_id) in failures:
        return {**figures, "detected": False, "failed": failures[str(scan_id)]}
    found = json.loads(layout.landmarks_2d(scan_id).read_text())
    errors = {}
    for name, detected in (("landmark_error_mm_median", True), ("template_landmark_error_mm_median", False)):
        lifted, units = read_lifted(layout, scan_id, detected)
        errors[name] = float(np.nanmedian(np.linalg.norm(lifted[LANDMARKS_USED] - truth[LANDMARKS_USED], axis=1) * MM_PER_UNIT[units]))
    quality = scan_quality(layout, scan_id, subdivisions)
    return {
        **figures,
        "detected": True,
        "view": found["view"],
        "confidence": found["confidence"],
        "units": units,
        **errors,
        "flame_scan_to_model_mm_median": quality.get("flame_fit", {}).get("scan_to_model_mm_median"),
        "scan_to_registration_mm_median": quality.get("arap_refine", {}).get("scan_to_registration_mm_median"),
        "scan_to_registration_mm_p95": quality.get("arap_refine", {}).get("scan_to_registration_mm_p95"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--subjects", type=int, default=2)
    parser.add_argument("--work", type=Path, help="keep the projects here (default: a temporary folder)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="own_scans_") as temporary:
        work = args.work or Path(temporary)
        simulated = work / "simulated"
        project(simulated, {"source": "synthetic", "subjects": args.subjects, "expressions": ["neutral_open"]})
        command = [sys.executable, "-m", "stages.acquire", "--root", str(simulated), "--params", str(simulated / "params.yaml")]
        subprocess.run(command, cwd=REPO, check=True, capture_output=True)
        source_layout = Layout(simulated)
        subjects = [f"{index:03d}" for index in range(args.subjects)]
        folder, truths = work / "scans", {}
        for subject in subjects:
            scan_id = ScanId(subject, "neutral_open")
            scan, truth = load_scan(source_layout.scan_mesh(scan_id)), read_truth(source_layout, scan_id)["landmarks"]
            for case, make in CASES.items():
                made, move = make(scan)
                save_scan(folder / f"{case}_{subject}" / "neutral_open" / "scan.ply", made)
                truths[f"{case}_{subject}"] = move(truth)
        user = work / "folder"
        params = project(user, {"source": "folder", "root": str(folder), "scan_units": "auto"})
        run_stages(user)
        layout = Layout(user)
        failures, acquired = read_reports(layout)
        cases = {
            case: {
                subject: scan_figures(
                    layout, ScanId(f"{case}_{subject}", "neutral_open"), truths[f"{case}_{subject}"],
                    params["arap_refine"]["subdivisions"], failures, acquired,
                )  # fmt: skip
                for subject in subjects
            }
            for case in CASES
        }
    for case, rows in cases.items():
        logger.info("%s: %s", case, rows)
    write_json(
        args.out,
        {
            "benchmark": "the folder source on synthetic scans made to look as users bring them (no ground truth in the folder)",
            "subjects": args.subjects,
            "cases": cases,
            "detected": f"{sum(r['detected'] for rows in cases.values() for r in rows.values())} of {len(CASES) * args.subjects}",
            "seconds": time.perf_counter() - started,
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        },
    )


if __name__ == "__main__":
    main()
