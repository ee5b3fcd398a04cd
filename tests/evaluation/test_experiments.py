"""Copying a DVC experiment's committed results out of its Git ref."""

from __future__ import annotations

import pytest
from conftest import git, repo_with_experiment

from nphm_core.evaluation.experiments import evaluation_at, experiment_ref, export_experiment


def test_an_experiments_metrics_and_report_are_copied_with_their_paths(tmp_path):
    # What dvc exp run commits: changed params, metrics and the report, on a ref of its own.
    baseline, experiment = repo_with_experiment(
        tmp_path / "repo",
        "ict-protocol",
        {"params.yaml": "data: {source: synthetic}\n"},
        {
            "params.yaml": "data: {source: ict}\n",
            "metrics/evaluate.json": '{"identity": {}}',
            "reports/evaluation.md": "# Evaluation\n",
            "reports/evaluation.png": b"\x89PNG\r\n\x1a\n\x00\xff",
            "reports/ablations.md": "not exported\n",
        },
    )
    repo = tmp_path / "repo"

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
