"""Copying a DVC experiment's committed results out of its Git ref."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from nphm_core.evaluation.experiments import evaluation_at, experiment_ref, export_experiment


def git(root: Path, *args: str) -> str:
    return subprocess.run(
        ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
        cwd=root,
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()


def test_an_experiments_metrics_and_report_are_copied_with_their_paths(tmp_path):
    repo = tmp_path / "repo"
    (repo / "metrics").mkdir(parents=True)
    git(repo, "init", "-q")
    (repo / "params.yaml").write_text("data: {source: synthetic}\n")
    git(repo, "add", "-A")
    git(repo, "commit", "-qm", "baseline")
    baseline = git(repo, "rev-parse", "HEAD")
    # What dvc exp run commits: changed params, metrics and the report, on a ref of its own.
    (repo / "params.yaml").write_text("data: {source: ict}\n")
    (repo / "metrics" / "evaluate.json").write_text('{"identity": {}}')
    (repo / "reports").mkdir()
    (repo / "reports" / "evaluation.md").write_text("# Evaluation\n")
    (repo / "reports" / "evaluation.png").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff")
    (repo / "reports" / "ablations.md").write_text("not exported\n")
    git(repo, "add", "-A")
    git(repo, "commit", "-qm", "experiment")
    experiment = git(repo, "rev-parse", "HEAD")
    git(repo, "update-ref", f"refs/exps/{baseline[:2]}/{baseline[2:]}/ict-protocol", experiment)
    git(repo, "reset", "-q", "--hard", baseline)

    written = export_experiment(repo, "ict-protocol", repo / "reports" / "ict-protocol")

    out = repo / "reports" / "ict-protocol"
    assert sorted(path.relative_to(out).as_posix() for path in written) == [
        "metrics/evaluate.json",
        "params.yaml",
        "reports/evaluation.md",
        "reports/evaluation.png",
    ]
    assert (out / "params.yaml").read_text() == "data: {source: ict}\n"
    assert (out / "reports" / "evaluation.png").read_bytes() == b"\x89PNG\r\n\x1a\n\x00\xff"
    assert experiment in (out / "EXPERIMENT.md").read_text() and baseline in (out / "EXPERIMENT.md").read_text()
    assert (repo / "params.yaml").read_text() == "data: {source: synthetic}\n"  # the workspace is untouched

    # what the ablation report reads of each experiment: its evaluation, at its commit
    assert evaluation_at(repo, experiment) == {"identity": {}}
    assert evaluation_at(repo, baseline) is None  # no evaluation at that revision
    assert evaluation_at(repo, "workspace") is None
    (repo / "metrics").mkdir(exist_ok=True)
    (repo / "metrics" / "evaluate.json").write_text('{"identity": {"nphm": {}}}')
    assert evaluation_at(repo, "workspace") == {"identity": {"nphm": {}}}


def test_an_unknown_experiment_name_is_a_lookup_error(tmp_path):
    git(tmp_path, "init", "-q")
    with pytest.raises(LookupError, match="no DVC experiment named 'nope'"):
        experiment_ref(tmp_path, "nope")
