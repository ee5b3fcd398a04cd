"""DVC experiments as records: a finished experiment's params, metrics and report copied out
of its Git ref (``dvc exp run -n NAME`` or ``dvc exp save -n NAME`` commits them to ``refs/exps/<baseline>/NAME``, the
baseline commit split after two characters; ``tools.experiments`` fetches that ref into the
project), so that the results of a long run can be read and committed next to
the code that made them."""

from __future__ import annotations

import json
import logging
import subprocess
from pathlib import Path

from nphm_core.pipeline.atomic import write_bytes
from nphm_core.pipeline.layout import Layout

logger = logging.getLogger(__name__)

EXPORTED = ("params.yaml", "dvc.lock", "metrics", "reports/evaluation.md", "reports/evaluation.png")
"""Paths (files or folders) copied from the experiment's commit."""


def _git(root: Path, *args: str) -> bytes:
    result = subprocess.run(["git", *args], cwd=root, capture_output=True, check=False)
    if result.returncode != 0:
        raise RuntimeError(f"git {' '.join(args)}: {' '.join(result.stderr.decode(errors='replace').split())}")
    return result.stdout


def file_at(root: Path, rev: str, path: str) -> bytes:
    """The bytes of ``path`` (relative to ``root``, POSIX) at Git revision ``rev``.

    Raises:
        RuntimeError: no such file at that revision.
    """
    return _git(root, "show", f"{rev}:{path}")


def evaluation_at(root: Path, rev: str) -> dict | None:
    """``metrics/evaluate.json`` at a revision (an experiment's commit), or in the work tree
    for ``"workspace"``; None where that revision has none (an experiment that stopped
    before ``evaluate``)."""
    path = Layout(root).metrics("evaluate")
    if rev == "workspace":
        return json.loads(path.read_text()) if path.exists() else None
    spec = f"{rev}:{path.relative_to(root).as_posix()}"
    if subprocess.run(["git", "cat-file", "-e", spec], cwd=root, capture_output=True, check=False).returncode != 0:
        return None
    return json.loads(_git(root, "show", spec))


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
        write_bytes(target, file_at(root, ref, path))
        written.append(target)
    commit = _git(root, "rev-parse", ref).decode().strip()
    baseline = _git(root, "rev-parse", f"{ref}^").decode().strip()
    write_bytes(
        destination / "EXPERIMENT.md",
        (
            f"# DVC experiment `{name}`\n\nCopied from `{ref}` (experiment commit {commit}, run on the code of "
            f"commit {baseline}) by `python -m tools.export_experiment {name}`.\n"
        ).encode(),
    )
    logger.info("%s: %d files from %s -> %s", name, len(written), ref, destination)
    return written
