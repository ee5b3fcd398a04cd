"""Copy a finished DVC experiment's params, metrics and evaluation report out of its Git
ref into ``reports/<name>/`` (``make repro-ict`` calls it for ``ict-protocol``).

``dvc exp run --temp -n NAME`` commits the experiment's params, metrics and
``cache: false`` reports to a ref ``refs/exps/<baseline>/<id>/NAME``, not to the
workspace; this copies them into a folder of the workspace, so that the results of a
long run can be read and committed next to the code that made them. A tool, not a DVC
stage (it reads Git, not pipeline artifacts).
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from pathlib import Path

from nphm_core.core.atomic import write_bytes
from nphm_core.core.layout import Layout

logger = logging.getLogger("export_experiment")

EXPORTED = ("params.yaml", "dvc.lock", "metrics", "reports/evaluation.md", "reports/evaluation.png")
"""Paths (files or folders) copied from the experiment's commit."""


def _git(root: Path, *args: str) -> bytes:
    result = subprocess.run(["git", *args], cwd=root, capture_output=True, check=False)
    if result.returncode != 0:
        raise RuntimeError(f"git {' '.join(args)}: {' '.join(result.stderr.decode(errors='replace').split())}")
    return result.stdout


def experiment_ref(root: Path, name: str) -> str:
    """The newest experiment ref named ``name`` (experiments on any baseline commit).

    Raises:
        LookupError: no experiment of that name.
    """
    refs = _git(root, "for-each-ref", "--sort=-creatordate", "--format=%(refname)", "refs/exps/").decode().split()
    named = [ref for ref in refs if ref.rsplit("/", 1)[-1] == name]
    if not named:
        raise LookupError(f"no DVC experiment named '{name}' in {root} (dvc exp list -A lists them)")
    return named[0]


def export_experiment(root: Path, name: str, destination: Path) -> list[Path]:
    """Copy :data:`EXPORTED` from experiment ``name``'s commit into ``destination``,
    keeping their relative paths; returns the files written."""
    ref = experiment_ref(root, name)
    listed = _git(root, "ls-tree", "-r", "--name-only", ref, "--", *EXPORTED).decode().splitlines()
    written = []
    for path in listed:
        target = destination / path
        write_bytes(target, _git(root, "show", f"{ref}:{path}"))
        written.append(target)
    commit = _git(root, "rev-parse", ref).decode().strip()
    baseline = _git(root, "rev-parse", f"{ref}^").decode().strip()
    write_bytes(
        destination / "EXPERIMENT.md",
        (
            f"# DVC experiment `{name}`\n\nCopied from `{ref}` (experiment commit {commit}, run on the code of "
            f"commit {baseline}) by `python -m stages.export_experiment {name}`.\n"
        ).encode(),
    )
    logger.info("%s: %d files from %s -> %s", name, len(written), ref, destination)
    return written


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m stages.export_experiment", description=__doc__)
    parser.add_argument("name", help="experiment name, as given to dvc exp run -n")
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
