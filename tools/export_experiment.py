"""Copy a finished DVC experiment's params, metrics and evaluation report out of its Git
ref into ``reports/<name>/`` and, with ``--model``, its trained NPHM as a model folder
(``make repro-ict`` calls it for ``ict-protocol`` with ``--model models/nphm``: the model
that ships with the project).

A tool, not a DVC stage: it reads Git, not pipeline artifacts
(:mod:`nphm_core.evaluation.experiments`); the model comes from the experiment's
checkout (``tools.experiments``), refused once that checkout has moved on from the
experiment.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from nphm_core.api import HeadModel
from nphm_core.evaluation.experiments import experiment_ref, export_experiment, file_at
from nphm_core.pipeline.errors import ParamsError
from nphm_core.pipeline.layout import Layout
from tools.experiments import CHECKOUTS

logger = logging.getLogger(__name__)


def export_model(root: Path, name: str, destination: Path) -> Path:
    """Write experiment ``name``'s trained NPHM (identity and expression) as a model folder.

    Raises:
        RuntimeError: the experiment's checkout is gone or holds another run than the
            experiment's commit (its ``dvc.lock`` differs).
        ParamsError: the checkout has no trained model.
    """
    checkout = root / CHECKOUTS / name
    lock = checkout / "dvc.lock"
    ref = experiment_ref(root, name)
    if not lock.is_file() or lock.read_bytes() != file_at(root, ref, "dvc.lock"):
        raise RuntimeError(
            f"{checkout}: its outputs are not those of experiment {name} ({ref}); "
            f"rerun `python -m tools.experiments` for it, then export"
        )
    return HeadModel.from_project(checkout).save(destination)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tools.export_experiment", description=__doc__)
    parser.add_argument("name", help="experiment name, as given to dvc exp run -n or dvc exp save -n")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root (a DVC repo)")
    parser.add_argument("--model", type=Path, help="also write the experiment's NPHM as a model folder here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    root = args.root.resolve()
    try:
        export_experiment(root, args.name, Layout(root).report_dir() / args.name)
        if args.model is not None:
            logger.info("%s: model folder %s", args.name, export_model(root, args.name, args.model))
    except (LookupError, RuntimeError, ParamsError) as error:
        print(f"export_experiment: {error}", file=sys.stderr)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
