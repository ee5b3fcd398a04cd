"""What every stage CLI shares: arguments, logging, params sections, layout, exit status."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import logging
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path

from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.errors import ParamsError, WriteError
from nphm_core.pipeline.layout import Layout
from nphm_core.pipeline.params import BaseParams, Section, describe_section, load_params_file, parse_section
from nphm_core.pipeline.process import FolderBusy, Stopped, end_with_parent, stop_on_signals
from nphm_core.pipeline.runner import FAILED, StageReport, fingerprint
from nphm_core.pipeline.stage_code import code_deps, code_fingerprint, params_keys
from nphm_core.pipeline.threads import pin_threads

PROJECT_ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass
class StageContext:
    """What a stage's ``main`` works with: its name, the artifact layout, ``base``, its
    validated sections (``model``: the ``--model`` one), the hash of how it computes (the
    code it runs, its code deps in ``dvc.yaml``, and ``base.threads``) and the chosen
    model's name."""

    stage: str
    layout: Layout
    base: BaseParams
    sections: dict[str, Section]
    computation: str
    model: str = ""
    params_path: Path = Path("params.yaml")

    def declared(self, section: str) -> list[str]:
        """The keys of ``section`` this stage lists as DVC params (its result depends on those)."""
        return params_keys(PROJECT_ROOT / "dvc.yaml", f"stages.{self.stage}", section)


def start(
    stage: str,
    doc: str,
    sections: dict[str, type[Section]],
    argv: list[str] | None = None,
    model_sections: dict[str, type[Section]] | None = None,
) -> StageContext:
    """Parse the CLI, set up logging, validate ``base`` and the stage's sections.

    ``model_sections`` (model name -> its section) adds ``--model``; the chosen model's
    section is validated as ``model``.
    Exits with status 2 and one line on stderr when params do not validate.
    """
    every: dict[str, type[Section]] = {"base": BaseParams, **sections}
    parser = argparse.ArgumentParser(
        prog=f"python -m stages.{stage}",
        description=doc,
        epilog="params.yaml keys read by this stage:\n"
        + "\n".join(describe_section(n, m) for n, m in {**every, **(model_sections or {})}.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--params", type=Path, default=Path("params.yaml"), help="params file (default: params.yaml)")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root holding data/ metrics/ previews/")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging (tracebacks of failed items)")
    if model_sections:
        parser.add_argument(
            "--model", choices=list(model_sections), default="nphm", help="which neural model's section to train (default: nphm)"
        )
    args = parser.parse_args(argv)
    if model_sections:
        every["model"] = model_sections[args.model]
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
    base = parsed.pop("base")
    pin_threads(base.threads)
    code = code_fingerprint(PROJECT_ROOT, code_deps(PROJECT_ROOT / "dvc.yaml", f"stages.{stage}"))
    computation = fingerprint(code, base.threads)
    return StageContext(
        stage, Layout(args.root.resolve()), base, parsed, computation, args.model if model_sections else "", args.params
    )


def stage_main(main: Callable[[list[str] | None], None]) -> Callable[[list[str] | None], None]:
    """Decorate a stage's ``main``: an artifact that cannot be written (disk full,
    permission denied), or a stage folder another run is writing, ends the stage with one
    line naming the file and status 1; params that cannot work with the data (a split
    leaving no training subject, a missing scan folder, a device that is not there) with one
    line naming the key and status 2. Run as the process (``python -m stages.<stage>``),
    SIGTERM or SIGINT (Ctrl-C), and the end of the process that started it (``dvc``
    killed), stop it with one line and status 128 + the signal, its pool workers with it;
    every finished item is kept for the next run."""

    @functools.wraps(main)
    def run(argv: list[str] | None = None) -> None:
        stage = Path(sys.modules[main.__module__].__file__ or "stage").stem  # __main__ under python -m
        owns_the_process = main.__module__ == "__main__"
        if owns_the_process:
            end_with_parent()
            stop_on_signals()
        try:
            main(argv)
        except (WriteError, ParamsError, FolderBusy) as error:
            print(f"{stage}: {error}", file=sys.stderr)
            raise SystemExit(2 if isinstance(error, ParamsError) else 1) from None
        except (Stopped, KeyboardInterrupt) as stop:
            if not owns_the_process:
                raise
            stop = stop if isinstance(stop, Stopped) else Stopped(signal.SIGINT)
            if "TORCHELASTIC_RUN_ID" not in os.environ:  # under torchrun its launcher says it
                print(f"{stage}: stopped by {stop.name}; finished items are kept for the next run", file=sys.stderr)
            sys.stdout.flush()
            sys.stderr.flush()
            # Leave at once: an interpreter exit would wait for the pool's running items.
            os._exit(128 + stop.signal_number)

    return run


def finish(context: StageContext, report: StageReport, metrics: dict) -> None:
    """Write the stage's metrics; exit non-zero only when items existed and none succeeded."""
    write_json(context.layout.metrics(report.stage), metrics)
    summary = report.summary()
    logging.getLogger(report.stage).info("%s: %s -> %s", report.stage, summary, context.layout.metrics(report.stage))
    if report.records and not report.ok_items:
        if summary[FAILED]:
            print(f"{report.stage}: every item failed; see {context.layout.report(report.stage)}", file=sys.stderr)
        else:
            print(
                f"{report.stage}: nothing to work on: all {len(report.records)} items were skipped "
                f"({report.records[0].item}: {report.records[0].reason}); see {context.layout.report(report.stage)}",
                file=sys.stderr,
            )
        raise SystemExit(1)
