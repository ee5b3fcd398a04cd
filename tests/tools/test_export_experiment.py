"""Exporting an experiment's trained model: only from the checkout that ran it."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import repo_with_experiment

from tools import export_experiment
from tools.experiments import CHECKOUTS


@pytest.fixture
def project(tmp_path) -> Path:
    """A repo with experiment ``ict-protocol`` on its ref and that experiment's checkout."""
    repo = tmp_path / "repo"
    lock = "stages: {train_identity: {outs: [{md5: abc}]}}\n"
    repo_with_experiment(repo, "ict-protocol", {"dvc.lock": "stages: {}\n"}, {"dvc.lock": lock})
    checkout = repo / CHECKOUTS / "ict-protocol"
    checkout.mkdir(parents=True)
    (checkout / "dvc.lock").write_text(lock)
    return repo


class _Saved:
    def __init__(self, loaded_from: Path):
        self.loaded_from = loaded_from

    def save(self, folder: Path) -> Path:
        folder.mkdir(parents=True)
        (folder / "from.txt").write_text(str(self.loaded_from))
        return folder


def test_the_model_comes_from_the_checkout_that_ran_the_experiment(project, tmp_path, monkeypatch):
    monkeypatch.setattr(export_experiment.HeadModel, "from_project", classmethod(lambda cls, root: _Saved(root)))
    folder = export_experiment.export_model(project, "ict-protocol", tmp_path / "models" / "nphm")
    assert (folder / "from.txt").read_text() == str(project / CHECKOUTS / "ict-protocol")


@pytest.mark.parametrize("moved_on", ["stages: {}\n", None])
def test_a_checkout_that_moved_on_or_is_gone_is_refused(project, tmp_path, monkeypatch, moved_on):
    monkeypatch.setattr(export_experiment.HeadModel, "from_project", classmethod(lambda cls, root: _Saved(root)))
    lock = project / CHECKOUTS / "ict-protocol" / "dvc.lock"
    if moved_on is None:
        lock.unlink()
    else:
        lock.write_text(moved_on)
    with pytest.raises(RuntimeError, match="not those of experiment ict-protocol"):
        export_experiment.export_model(project, "ict-protocol", tmp_path / "models" / "nphm")
    assert not (tmp_path / "models").exists()
