"""Choosing the PCA fits' ridge weight on validation subjects (stage ``tune_pca``)."""

from __future__ import annotations

import json

import pydantic
import pytest

from nphm_core.evaluation.config import TunePcaParams
from nphm_core.evaluation.tune_pca import choose_regularisation, read_regularisation, split_validation
from nphm_core.pipeline.layout import Layout, SubjectId
from nphm_core.pipeline.runner import FAILED, OK, ItemRecord, StageReport

GRID = (0.1, 1.0, 10.0)
REFITTED = {"global_pca": {"identity_components": 3}, "local_pca": {"identity_components": 3}}


def record(subject: str, global_pca: dict, local_pca: dict, status: str = OK) -> ItemRecord:
    values = {"face_chamfer_l1_mm": {"global_pca": global_pca, "local_pca": local_pca}} if status == OK else {}
    return ItemRecord(subject, status, "" if status == OK else "no depth", 1.0, values, "fp")


def test_the_weight_of_lowest_mean_chamfer_over_every_validation_scan_wins():
    # Global: 1.0 is best on average over the three scans (2.0, 1.5, 2.5 -> mean 2.0).
    # Local: 0.1 and 10 tie on the mean; the tie goes to the larger weight.
    report = StageReport(
        "tune_pca",
        [
            record(
                "004",
                {"0.1": [3.0, 2.0], "1.0": [2.0, 1.5], "10.0": [2.5, 2.5]},
                {"0.1": [1.0, 3.0], "1.0": [3.0, 3.0], "10.0": [2.0, 2.0]},
            ),
            record("005", {"0.1": [4.0], "1.0": [2.5], "10.0": [2.4]}, {"0.1": [2.0], "1.0": [3.0], "10.0": [2.0]}),
            record("006", {}, {}, status=FAILED),
        ],
    )
    chosen = choose_regularisation(report, GRID, REFITTED)
    assert chosen["global_pca"]["regularisation"] == 1.0
    assert chosen["global_pca"]["face_chamfer_l1_mm"] == pytest.approx({"0.1": 3.0, "1.0": 2.0, "10.0": 2.4666666})
    assert chosen["global_pca"]["scans"] == 3
    assert chosen["local_pca"]["regularisation"] == 10.0


def test_no_fitted_validation_subject_is_an_error():
    with pytest.raises(ValueError, match="no validation subject"):
        choose_regularisation(StageReport("tune_pca", [record("004", {}, {}, status=FAILED)]), GRID, REFITTED)


def test_a_baseline_the_refit_could_not_make_fails_alone_with_its_reason(tmp_path):
    """One expression scan left to refit on: both PCA baselines fail with the reason, the
    chosen-weights file says so, and the evaluation reads no weight for them."""
    refitted = {"global_pca": {"error": "a PCA needs at least 2 samples, got 1"}, "local_pca": {"error": "too few"}}
    chosen = choose_regularisation(StageReport("tune_pca", []), GRID, refitted)
    assert chosen == {
        "global_pca": {"error": "refit on the other training subjects: a PCA needs at least 2 samples, got 1"},
        "local_pca": {"error": "refit on the other training subjects: too few"},
    }
    one_failed = {**REFITTED, "local_pca": {"error": "too few"}}
    report = StageReport("tune_pca", [record("004", {"0.1": [2.0], "1.0": [1.0], "10.0": [3.0]}, {})])
    chosen = choose_regularisation(report, GRID, one_failed)
    assert chosen["global_pca"]["regularisation"] == 1.0 and "error" in chosen["local_pca"]
    layout = Layout(tmp_path)
    layout.pca_regularisation().parent.mkdir(parents=True)
    layout.pca_regularisation().write_text(json.dumps(chosen))
    assert read_regularisation(layout) == {"global_pca": 1.0}


def test_validation_subjects_are_the_last_training_subjects_and_leave_two_to_refit():
    training = [SubjectId(name) for name in ("003", "000", "002", "001")]
    refit, validation = split_validation(training, 2)
    assert [s.subject for s in refit] == ["000", "001"] and [s.subject for s in validation] == ["002", "003"]
    with pytest.raises(ValueError, match="validation_subjects is 3 but there are 4 training subjects"):
        split_validation(training, 3)


def test_the_grid_is_sorted_and_negative_weights_are_refused():
    assert TunePcaParams(regularisation_grid=[10.0, 0.1, 1.0, 1.0]).regularisation_grid == [0.1, 1.0, 10.0]
    with pytest.raises(pydantic.ValidationError, match="non-negative"):
        TunePcaParams(regularisation_grid=[1.0, -0.5])


def test_chosen_weights_are_read_back_and_a_missing_file_gives_none(tmp_path):
    layout = Layout(tmp_path)
    assert read_regularisation(layout) == {}
    layout.pca_regularisation().parent.mkdir(parents=True)
    layout.pca_regularisation().write_text(
        json.dumps({"global_pca": {"regularisation": 1.0}, "local_pca": {"regularisation": 10.0}})
    )
    assert read_regularisation(layout) == {"global_pca": 1.0, "local_pca": 10.0}
