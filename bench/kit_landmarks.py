"""Benchmark the front half on meshes nobody on this team made: ICT-FaceKit's own OBJ files
(``original/``: colourless, centimetres, the kit's axes and vertex order), as a user's
folder scans would arrive, against the kit's landmark vertices.

Each mesh goes through :func:`nphm_core.frontend.scan_landmarks.scan_landmarks` with
``units="auto"`` and the default params (the folder source's template, the synthetic head,
gives the canonical landmarks the units are estimated against). The kit's landmarks are the
compact npz's vertices (neutral plus the mesh's identity or expression delta) at its
``landmarks68`` ids. Reported per mesh: the units found, the view, the detector's
confidence, and the distance (mm) of the inner 51 iBUG landmarks to the kit's, with the
median per group; with the synthetic template's landmark calibration (what the folder
source's backproject applies) and without it. Issue 11's bar for scans of other origins: every scan detected, inner-51
median <= 3 mm.

    python -m bench.kit_landmarks --out bench/results/kit_landmarks.json [--kit ../shared/data/ict-facekit]
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
from pathlib import Path

import numpy as np

from nphm_core.frontend.config import LandmarksParams
from nphm_core.frontend.landmarks.calibration import LandmarkCalibration, calibrate_landmarks
from nphm_core.frontend.scan_landmarks import scan_landmarks
from nphm_core.geometry.units import MM_PER_UNIT, NPHM_UNITS_PER_METRE
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.errors import ScanError
from nphm_core.scans.render import RenderParams
from nphm_core.scans.scan_io import load_observation
from nphm_core.sources.config import DataParams
from nphm_core.sources.synthetic_head import build_synthetic_head_model

logger = logging.getLogger("bench.kit_landmarks")

REPO = Path(__file__).resolve().parents[1]
INNER = np.arange(17, 68)
GROUPS = {"brows": range(17, 27), "nose": range(27, 36), "eyes": range(36, 48), "mouth": range(48, 68)}
TARGET_MEDIAN_MM = 3.0


def kit_landmarks(kit: np.lib.npyio.NpzFile, name: str) -> np.ndarray:
    """(68, 3) the kit's landmark vertices on the mesh ``name`` (cm, the kit's frame)."""
    if name == "generic_neutral_mesh":
        offsets = 0.0
    elif name.startswith("identity"):
        offsets = kit["identity_deltas"][int(name[len("identity") :])]
    else:
        offsets = kit["expression_deltas"][list(kit["expression_names"]).index(name)]
    return (kit["neutral"] + offsets)[kit["landmarks68"]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--kit", type=Path, default=(REPO / DataParams().ict_path).parent, help="default: the folder of data.ict_path's default")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    template = build_synthetic_head_model(seed=0)
    canonical = NPHM_UNITS_PER_METRE * template.landmarks(template.v_template)
    calibration = calibrate_landmarks(template, RenderParams(), LandmarksParams(), seed=0)
    results: dict[str, dict] = {"as_detected": {}, "calibrated": {}}
    with np.load(args.kit / "ict_facekit_light.npz") as kit:
        for path in sorted((args.kit / "original").glob("*.obj")):
            for name, figures in measure(path, kit_landmarks(kit, path.stem), canonical, calibration).items():
                results[name][path.stem] = figures
                logger.info("%s %s: %s", name, path.stem, figures)
    for name, meshes in results.items():
        medians = [mesh["inner51_mm_median"] for mesh in meshes.values() if mesh["detected"]]
        results[name] = {
            "meshes": meshes,
            "detected": f"{len(medians)} of {len(meshes)}",
            "inner51_mm_median_of_medians": float(np.median(medians)) if medians else None,
            "target_met": bool(medians) and len(medians) == len(meshes) and max(medians) <= TARGET_MEDIAN_MM,
        }
    write_json(
        args.out,
        {
            "benchmark": "front half on ICT-FaceKit's own OBJ files (colourless, cm) against the kit's landmark vertices",
            "calibrated": "landmarks moved by the synthetic template's calibration (the folder source's), as backproject does",
            "as_detected": "the same without the calibration",
            **results,
            "target_inner51_mm_median": TARGET_MEDIAN_MM,
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        },
    )


def measure(path: Path, truth: np.ndarray, canonical: np.ndarray, calibration: LandmarkCalibration) -> dict[str, dict]:
    """One mesh's front half against the kit's landmarks (mm): as detected, and moved onto
    the template's convention by ``calibration``."""
    try:
        found = scan_landmarks(load_observation(path), "auto", canonical, path.name, calibration=calibration)
    except ScanError as error:
        return {name: {"detected": False, "error": str(error)} for name in ("as_detected", "calibrated")}
    figures = {}
    for name, points in (("as_detected", found.points), ("calibrated", found.template_points)):
        distance = np.linalg.norm(points - truth, axis=1) * MM_PER_UNIT[found.units]
        inner = distance[INNER][np.isfinite(distance[INNER])]
        figures[name] = {
            "detected": True,
            "units": found.units,
            "mm_per_unit_estimate": found.mm_per_unit_estimate,
            "view": found.view.describe(),
            "confidence": found.view.detection.confidence,
            "inner51_kept": int(len(inner)),
            "inner51_mm_median": float(np.median(inner)),
            "inner51_mm_p90": float(np.percentile(inner, 90)),
            "group_mm_median": {group: float(np.nanmedian(distance[list(ids)])) for group, ids in GROUPS.items()},
        }
    return figures


if __name__ == "__main__":
    main()
