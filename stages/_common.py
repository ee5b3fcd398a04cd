"""What every stage CLI shares: arguments, logging, params sections, layout, exit status."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from nphm_core.atomic import write_json
from nphm_core.errors import ParamsError
from nphm_core.layout import Layout
from nphm_core.params import BaseParams, ModelParams, Section, describe_section, load_params_file, parse_section
from nphm_core.runner import StageReport, code_fingerprint

if TYPE_CHECKING:
    from nphm_core.training import Distributed

PROJECT_ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass
class StageContext:
    layout: Layout
    base: BaseParams
    sections: dict[str, Section]
    code: str
    model: str = ""


MODELS = ("nphm", "npm")
"""Neural head models; each has a params section of its name (:class:`ModelParams`)."""


def start(
    stage: str, doc: str, sections: dict[str, type[Section]], argv: list[str] | None = None, with_model: bool = False
) -> StageContext:
    """Parse the CLI, set up logging, validate ``base`` and the stage's sections.

    ``with_model`` adds ``--model``; the chosen model's section is validated as ``model``.
    Exits with status 2 and one line on stderr when params do not validate.
    """
    every = {"base": BaseParams, **sections, **({"model": ModelParams} if with_model else {})}
    parser = argparse.ArgumentParser(
        prog=f"python -m stages.{stage}",
        description=doc,
        epilog="params.yaml keys read by this stage:\n"
        + "\n".join(describe_section("nphm | npm" if n == "model" else n, m) for n, m in every.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--params", type=Path, default=Path("params.yaml"), help="params file (default: params.yaml)")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root holding data/ metrics/ previews/")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging (tracebacks of failed items)")
    if with_model:
        parser.add_argument(
            "--model", choices=MODELS, default="nphm", help="which neural model's section to train (default: nphm)"
        )
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        raw = load_params_file(args.params)
        names = {name: args.model if name == "model" else name for name in every}
        parsed = {name: parse_section(raw, names[name], model) for name, model in every.items()}
    except ParamsError as error:
        print(f"{stage}: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    code = code_fingerprint(PROJECT_ROOT / "nphm_core", PROJECT_ROOT / "stages" / f"{stage}.py")
    return StageContext(Layout(args.root.resolve()), parsed.pop("base"), parsed, code, args.model if with_model else "")


def torch_threads_per_worker(context: StageContext, items: int) -> int:
    """Torch threads for each local worker, so that parallel workers share the cores
    instead of oversubscribing them (a Dask cluster's workers get one each)."""
    if context.base.executor.scheduler:
        return 1
    workers = min(context.base.executor.workers, max(1, items))
    return max(1, (os.cpu_count() or 1) // workers)


def finish(context: StageContext, report: StageReport, metrics: dict) -> None:
    """Write the stage's metrics; exit non-zero only when items existed and none succeeded."""
    write_json(context.layout.metrics(report.stage), metrics)
    summary = report.summary()
    logging.getLogger(report.stage).info("%s: %s -> %s", report.stage, summary, context.layout.metrics(report.stage))
    if report.records and not report.ok_items:
        print(f"{report.stage}: every item failed; see {context.layout.report(report.stage)}", file=sys.stderr)
        raise SystemExit(1)


@contextlib.contextmanager
def training_session(stage: str, context: StageContext) -> Iterator["Distributed"]:
    """This process's place in a (possibly ``torchrun``) training run on ``base.device``.

    A :class:`~nphm_core.training.TrainingError` ends the stage with its one line on
    stderr and status 1; the process group is closed either way.
    """
    # Imported here: torch would slow every other stage's start.
    from nphm_core.training import TrainingError, close_distributed, init_distributed

    distributed = init_distributed(context.base.device)
    try:
        yield distributed
    except TrainingError as error:
        print(f"{stage}: {error}", file=sys.stderr)
        raise SystemExit(1) from None
    finally:
        close_distributed()
