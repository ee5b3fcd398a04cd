"""Copy a finished DVC experiment's params, metrics and evaluation report out of its Git
ref into ``reports/<name>/`` (``make repro-ict`` calls it for ``ict-protocol``).

A tool, not a DVC stage: it reads Git, not pipeline artifacts
(:mod:`nphm_core.evaluation.experiments`).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from nphm_core.evaluation.experiments import export_experiment
from nphm_core.pipeline.layout import Layout


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tools.export_experiment", description=__doc__)
    parser.add_argument("name", help="experiment name, as given to dvc exp run -n or dvc exp save -n")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root (a DVC repo)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    root = args.root.resolve()
    try:
        export_experiment(root, args.name, Layout(root).report_dir() / args.name)
    except (LookupError, RuntimeError) as error:
        print(f"export_experiment: {error}", file=sys.stderr)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
