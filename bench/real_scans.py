"""Fit a trained model to real scans of people nobody here made, as a user would, and say
how well each fit matches its scan.

Each mesh file under ``--scans`` is one person's neutral scan; it goes through
``python -m tools.head_model fit --units auto --mode identity`` (landmarks found on its
render, the units estimated, the similarity refined with the code) with the model folder
``--model`` (default: the one that ships, ``models/nphm``). Per scan the result holds the
file's name and SHA-256 (the scans themselves stay where they are: their licences are
their owners'), its size and colours, the units found, the fit's residual and its
``surface_match`` (the fit against the scan in the scan's own mm over the scan's
footprint: :mod:`nphm_core.geometry.footprint`), the fit's seconds, and whether it meets
issue 27's bar: normal consistency >= 0.96 and F@1mm >= 0.7.

    python -m bench.real_scans --scans DIR [DIR ...] --out bench/results/real_scans.json \\
        [--model models/nphm] [--work DIR]

``make bench REAL_SCANS=DIR`` runs it; without scans there is nothing to measure.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from nphm_core.api.observations import observation_files
from nphm_core.pipeline.atomic import write_json
from nphm_core.scans.scan_io import load_scan
from tools import head_model

logger = logging.getLogger("bench.real_scans")

REPO = Path(__file__).resolve().parents[1]
BAR_NORMAL_CONSISTENCY = 0.96
BAR_FSCORE_1MM = 0.7


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def fit_scan(path: Path, model: Path, work: Path) -> dict:
    """One scan through ``tools.head_model fit``: its record (module docstring)."""
    scan = load_scan(path)
    out = work / path.stem
    start = time.perf_counter()
    head_model.main(["--model-dir", str(model), "fit", str(out), str(path), "--units", "auto", "--mode", "identity"])
    seconds = time.perf_counter() - start
    written = json.loads((out / "codes.json").read_text())
    fitted = next(iter(written["scans"].values()))
    match = fitted.get("surface_match")
    return {
        "file": path.name,
        "sha256": _sha256(path),
        "vertices": int(len(scan.vertices)),
        "faces": int(len(scan.faces)),
        "colours": scan.vertex_colors is not None,
        "similarity_scale": written["similarity"]["s"],
        "residual_mm_median": fitted["residual_mm_median"],
        "surface_match": match,
        "seconds": seconds,
        "meets_bar": bool(
            match is not None
            and match["normal_consistency"] >= BAR_NORMAL_CONSISTENCY
            and match["fscore_1mm"] >= BAR_FSCORE_1MM
        ),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", type=Path, nargs="+", required=True, help="folders or files of real scans, one person each")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--model", type=Path, default=REPO / "models" / "nphm", help="the model folder to fit")
    parser.add_argument("--work", type=Path, help="where the fits go (default: a temporary folder)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    files = [path for given in args.scans for path in observation_files([given])]
    card = json.loads((args.model / "model.json").read_text())["card"]
    with tempfile.TemporaryDirectory(prefix="real_scans_") as scratch:
        work = args.work or Path(scratch)
        scans = {}
        for path in files:
            scans[path.name] = fit_scan(path, args.model, work)
            logger.info("%s: %s", path.name, scans[path.name]["surface_match"])
    results = {
        "benchmark": "a trained model fitted to real scans nobody here made (tools.head_model fit --units auto)",
        "model": {"folder": args.model.name, "code_version": card.get("code_version"), "source": (card.get("data") or {}).get("source")},
        "bar": {"normal_consistency": BAR_NORMAL_CONSISTENCY, "fscore_1mm": BAR_FSCORE_1MM},
        "scans": scans,
        "bar_met": all(scan["meets_bar"] for scan in scans.values()) if scans else False,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": torch.get_num_threads()},
    }
    write_json(args.out, results)


if __name__ == "__main__":
    main()
