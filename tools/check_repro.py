"""Compare a run's metrics with the committed ones against the tolerances in
``reproducibility.yaml``; exit 1 when any metric is out of its tolerance.

    python -m tools.check_repro                      # metrics/ of the work tree against HEAD's
    python -m tools.check_repro --against 97094ab    # against another commit's
    python -m tools.check_repro --against ../other-clone/metrics   # against another run's folder
    python -m tools.check_repro --metrics other/metrics --measure   # the largest difference per rule

``make check-repro`` runs the pipeline first (on a fresh clone: all of it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

from nphm_core.pipeline.errors import ParamsError
from nphm_core.pipeline.reproducibility import compare, load_tolerances

ROOT = Path(__file__).resolve().parents[1]


def committed_metrics(revision: str) -> dict[str, dict]:
    """Every ``metrics/*.json`` of ``revision``: stage name -> its metrics."""
    listing = subprocess.run(
        ["git", "ls-tree", "--name-only", f"{revision}:metrics"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    if listing.returncode != 0:
        raise SystemExit(f"check_repro: {revision}: no metrics/ folder ({listing.stderr.strip()})")
    out = {}
    for name in listing.stdout.split():
        if name.endswith(".json"):
            shown = subprocess.run(["git", "show", f"{revision}:metrics/{name}"], cwd=ROOT, capture_output=True, text=True, timeout=60)
            out[name[: -len(".json")]] = json.loads(shown.stdout)
    return out


def folder_metrics(folder: Path) -> dict[str, dict]:
    return {path.stem: json.loads(path.read_text()) for path in sorted(folder.glob("*.json"))}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tools.check_repro", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--metrics", type=Path, default=ROOT / "metrics", help="the run's metrics folder (default: metrics/)")
    parser.add_argument(
        "--against", default="HEAD", help="the reference: a commit whose metrics/ to read, or a metrics folder (default: HEAD)"
    )
    parser.add_argument("--tolerances", type=Path, default=ROOT / "reproducibility.yaml", help="the tolerance file")
    parser.add_argument("--measure", action="store_true", help="print the largest difference under each rule (to justify them)")
    parser.add_argument("--out", type=Path, help="write every comparison as JSON here")
    args = parser.parse_args(argv)
    try:
        tolerances = load_tolerances(args.tolerances)
    except ParamsError as error:
        raise SystemExit(f"check_repro: {error}") from None
    reference = folder_metrics(Path(args.against)) if Path(args.against).is_dir() else committed_metrics(args.against)
    differences = compare(reference, folder_metrics(args.metrics), tolerances)
    if args.out:
        args.out.write_text(json.dumps([dataclasses.asdict(d) for d in differences], indent=1, default=repr) + "\n")
    if args.measure:
        for rule in (*tolerances.rules, tolerances.default):
            under = [d for d in differences if d.difference is not None and tolerances.rule(d.key) is rule]
            worst = max(under, key=lambda d: d.difference, default=None)
            shown = f"{worst.difference:.3g} at {worst.key}" if worst else "no metric"
            print(f"{rule.match}: {len(under)} metrics, largest difference {shown}")
    failed = [d for d in differences if not d.ok]
    for d in failed:
        detail = f"differs by {d.difference:.3g} > {d.allowed:.3g}" if d.difference is not None else "differs"
        print(f"  {d.key}: committed {d.committed!r}, this run {d.fresh!r} ({detail})")
    print(f"check_repro: {len(differences) - len(failed)} of {len(differences)} metrics within tolerance of {args.against}'s"
          f" ({args.tolerances.name}); timings not compared")
    if failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
