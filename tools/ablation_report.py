"""Write ``reports/ablations.md`` (paper Table 4) from the DVC experiments of this project
(``make ablations`` runs them); reads ``dvc exp show --json``."""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
from pathlib import Path

from nphm_core.evaluation.ablations import named_runs, write_ablation_report
from nphm_core.evaluation.experiments import evaluation_at
from nphm_core.pipeline.layout import Layout


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tools.ablation_report", description=__doc__)
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root (a DVC repo)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    dvc = Path(sys.executable).with_name("dvc")
    # -A: experiments stay attached to the commit they ran on.
    shown = subprocess.run(
        [str(dvc), "exp", "show", "--json", "-A"], cwd=args.root, capture_output=True, text=True, check=False
    )
    if shown.returncode != 0:
        print(f"ablation_report: dvc exp show failed: {' '.join(shown.stderr.split())[-300:]}", file=sys.stderr)
        raise SystemExit(1)
    root = args.root.resolve()
    runs = write_ablation_report(Layout(root), named_runs(json.loads(shown.stdout)), lambda rev: evaluation_at(root, rev))
    logging.getLogger("ablation_report").info(
        "%d runs -> %s", len(runs), Layout(root).report_dir() / "ablations.md"
    )


if __name__ == "__main__":
    main()
