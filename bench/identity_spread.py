"""Benchmark registration against the identity spread: the front half and the registration
figures of simulated heads drawn ever farther from the mean of the identity space.

For each source (the synthetic head, ICT-FaceKit), each spread (``data.scanner.identity_std``,
in units of the source's own identity standard deviation) and each seed (``base.seed``: other
people, poses and scanner noise), a fresh project of ``--subjects`` subjects with the
neutral expression runs the stages ``acquire`` .. ``arap_refine`` with the project's params
otherwise, and the truth-based figures of their metrics are collected: back-projected
landmarks (median mm), rigid rotation (median deg; and split, see ``FIGURES``), FLAME-fit
and ARAP correspondence (median mm). Output: one JSON (every point, and the median over seeds per spread) and a
plot of the four figures against the spread, one line per source.

The project's registration params were chosen on the curve's seeds (``--role tuning``, 0 and
1); ``--role held_out`` marks a run on seeds the tuning never saw (other people, poses and
noise), whose medians are checked against the bars (``bars_met``):

    python -m bench.identity_spread --out bench/results/identity_spread.json \\
        [--sources synthetic ict] [--spreads 1 1.5 2 2.5] [--seeds 0 1] [--subjects 3]
    python -m bench.identity_spread --out bench/results/identity_spread_held_out.json \\
        --role held_out --sources ict --spreads 2 --seeds 2 3 4 5 6 7 8 9
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import yaml

from nphm_core.pipeline.atomic import write_json
from nphm_core.scans.previews import save_png
from nphm_core.sources.config import DataParams

logger = logging.getLogger("bench.identity_spread")

REPO = Path(__file__).resolve().parents[1]
STAGES = ("acquire", "render", "landmarks", "backproject", "rigid_align", "flame_fit", "arap_refine")
FIGURES = {
    "backproject_mm": ("backproject", "template_landmark_error_mm_median"),
    "backproject_detected_mm": ("backproject", "landmark_error_mm_median"),
    "rotation_deg": ("rigid_align", "rotation_error_deg_median"),
    "flame_correspondence_mm": ("flame_fit", "correspondence_error_mm_median"),
    "arap_correspondence_mm": ("arap_refine", "correspondence_error_mm_median"),
    "rotation_vs_ideal_landmarks_deg": ("rigid_align", "rotation_vs_ideal_landmarks_deg_median"),
    "canonical_rotation_deg": ("flame_fit", "canonical_rotation_error_deg_median"),
}
"""figure -> (stage, key of its metrics). The back-projected landmarks are on the template's
convention (``backproject_mm``: calibrated, what the registration fits; the simulated
sources' truth is the template's own landmarks) and as detected. Of the rotations against the scanner's pose:
``rotation_deg`` is rigid_align's landmark frame, ``rotation_vs_ideal_landmarks_deg`` that
frame against the same fit on the true landmarks (the detector's share), and
``canonical_rotation_deg`` the canonical frame every later stage uses (the landmark frame
refined by the FLAME fit, which knows the identity)."""
BARS = {
    "backproject_mm": 3.0, "backproject_detected_mm": 3.0, "rotation_deg": 2.0, "flame_correspondence_mm": 3.0, "arap_correspondence_mm": 2.5,
    "rotation_vs_ideal_landmarks_deg": 2.0, "canonical_rotation_deg": 2.0,
}  # fmt: skip
"""Issue 14's bars at twice the default spread on ICT, drawn on the plot (the back-projection
bar on both conventions, the rotation bar on both parts of the split)."""
TUNING_SEEDS = (0, 1)
"""The seeds the registration params were chosen on: a held-out run may not use them."""


def run_point(work: Path, source: str, spread: float, seed: int, args: argparse.Namespace) -> dict:
    """One project: its params, the stages run, the figures read back."""
    root = work / f"{source}_{spread:g}_{seed}"
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["base"]["seed"] = seed
    params["data"].update(source=source, subjects=args.subjects, expressions=list(args.expressions))
    params["data"]["ict_path"] = str(Path(args.ict_path).resolve())
    params["data"]["scanner"].update(identity_std=spread, vertices=args.vertices)
    for assignment in args.set:
        key, value = assignment.split("=", 1)
        *path, last = key.split(".")
        section = params
        for name in path:
            section = section[name]
        section[last] = yaml.safe_load(value)
    root.mkdir(parents=True, exist_ok=True)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    started = time.perf_counter()
    for stage in STAGES:
        command = [sys.executable, "-m", f"stages.{stage}", "--root", str(root), "--params", str(root / "params.yaml")]
        result = subprocess.run(command, cwd=REPO, capture_output=True, text=True)
        if result.returncode != 0:
            tail = " ".join(result.stderr.split()[-40:])
            raise RuntimeError(f"{source} spread {spread} seed {seed}: {stage} failed: {tail}")
    figures = {}
    for name, (stage, key) in FIGURES.items():
        figures[name] = json.loads((root / "metrics" / f"{stage}.json").read_text()).get(key)
    detection = json.loads((root / "metrics" / "landmarks.json").read_text())["detection_rate"]
    point = {"source": source, "spread": spread, "seed": seed, **figures, "detection_rate": detection}
    logger.info("%s spread %g seed %d (%.0f s): %s", source, spread, seed, time.perf_counter() - started, figures)
    return point


def summarise(points: list[dict]) -> dict:
    """source -> spread -> figure -> median over the seeds."""
    summary: dict = {}
    for point in points:
        summary.setdefault(point["source"], {}).setdefault(f"{point['spread']:g}", []).append(point)
    return {
        source: {
            spread: {name: statistics.median(p[name] for p in rows) for name in (*FIGURES, "detection_rate")}
            for spread, rows in by_spread.items()
        }
        for source, by_spread in summary.items()
    }


def bars_met(summary: dict) -> dict[str, bool]:
    """figure -> whether ICT's median over the seeds at twice the default spread is within its
    :data:`BARS` (empty when the run has no ICT point at 2 sd)."""
    at_2x = summary.get("ict", {}).get("2")
    if at_2x is None:
        return {}
    return {name: at_2x[name] is not None and at_2x[name] <= bar for name, bar in BARS.items()}


def plot(summary: dict, path: Path) -> None:
    """One panel per figure (two a row) of the median against the spread, a line per source."""
    width, height, margin = 360, 260, 40
    colours = {"synthetic": (200, 120, 0), "ict": (0, 120, 220)}
    panels = []
    for name in FIGURES:
        image = np.full((height, width, 3), 255, np.uint8)
        curves = {
            source: [(float(spread), values[name]) for spread, values in by_spread.items() if values[name] is not None]
            for source, by_spread in summary.items()
        }
        values = [v for curve in curves.values() for _, v in curve] + [BARS[name]]
        spreads = [s for curve in curves.values() for s, _ in curve] or [1.0]
        low_x, high_x, high_y = min(spreads), max(max(spreads), min(spreads) + 1e-6), 1.2 * max(values)

        def at(x: float, y: float) -> tuple[int, int]:
            u = margin + (x - low_x) / (high_x - low_x) * (width - 2 * margin)
            return int(u), int(height - margin - y / high_y * (height - 2 * margin))

        cv2.line(image, at(low_x, BARS[name]), at(high_x, BARS[name]), (200, 0, 0), 1)
        for source, curve in curves.items():
            curve.sort()
            for (x0, y0), (x1, y1) in zip(curve, curve[1:]):
                cv2.line(image, at(x0, y0), at(x1, y1), colours.get(source, (0, 0, 0)), 2)
            for x, y in curve:
                cv2.circle(image, at(x, y), 3, colours.get(source, (0, 0, 0)), -1)
        cv2.putText(image, f"{name} (bar red)", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        cv2.putText(image, f"spread {low_x:g}..{high_x:g} sd; max {high_y:.2f}", (8, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        panels.append(image)
    header = np.full((24, 2 * width, 3), 255, np.uint8)
    legend = "median over seeds;  " + "  ".join(f"{source}: {'orange' if source == 'synthetic' else 'blue'}" for source in summary)
    cv2.putText(header, legend, (8, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    rows = [np.hstack(panels[i : i + 2] + [np.full_like(panels[0], 255)] * (i + 2 - len(panels))) for i in range(0, len(panels), 2)]
    save_png(path, np.vstack([header, *rows]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="JSON of the points and medians; the plot beside it (.png)")
    parser.add_argument("--sources", nargs="+", default=["synthetic", "ict"], choices=["synthetic", "ict"])
    parser.add_argument("--spreads", nargs="+", type=float, default=[1.0, 1.5, 2.0, 2.5])
    parser.add_argument("--seeds", nargs="+", type=int, default=list(TUNING_SEEDS))
    parser.add_argument(
        "--role", choices=["tuning", "held_out"], default="tuning",
        help="held_out: seeds the params were not chosen on (refused if any is a tuning seed); the bars are checked",
    )  # fmt: skip
    parser.add_argument("--subjects", type=int, default=3)
    parser.add_argument("--expressions", nargs="+", default=["neutral_open"])
    parser.add_argument("--vertices", type=int, default=60000, help="scanner vertices per scan")
    parser.add_argument("--ict-path", default=str(REPO / DataParams().ict_path), help="default: data.ict_path's default")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="params overrides, e.g. flame_fit.shape_components=10")
    parser.add_argument("--work", type=Path, help="keep the projects here (default: a temporary folder)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.role == "held_out" and set(args.seeds) & set(TUNING_SEEDS):
        parser.error(f"--role held_out: seeds {sorted(set(args.seeds) & set(TUNING_SEEDS))} are tuning seeds {list(TUNING_SEEDS)}")
    sources = [s for s in args.sources if s != "ict" or Path(args.ict_path).exists()]
    if sources != args.sources:
        logger.warning("ICT-FaceKit not found at %s: the ICT curve is skipped", args.ict_path)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="identity_spread_") as temporary:
        work = args.work or Path(temporary)
        points = [
            run_point(work, source, spread, seed, args)
            for source in sources for spread in args.spreads for seed in args.seeds
        ]  # fmt: skip
    summary = summarise(points)
    write_json(
        args.out,
        {
            "benchmark": "front half and registration against the identity spread (data.scanner.identity_std)",
            "role": args.role,
            "seeds": args.seeds,
            "subjects_per_point": args.subjects,
            "expressions": args.expressions,
            "scanner_vertices": args.vertices,
            "overrides": args.set,
            "bars_at_2x_on_ict": BARS,
            "median_over_seeds": summary,
            **({"bars_met": bars_met(summary)} if args.role == "held_out" else {}),
            "points": points,
            "seconds": time.perf_counter() - started,
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        },
    )
    plot(summary, args.out.with_suffix(".png"))
    logger.info("%s", json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
