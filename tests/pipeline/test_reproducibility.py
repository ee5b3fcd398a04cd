import json
import subprocess
import sys

import pytest
import yaml
from conftest import PROJECT_ROOT

from nphm_core.pipeline.errors import ParamsError
from nphm_core.pipeline.reproducibility import Tolerance, Tolerances, compare, load_tolerances, metric_leaves

TOLERANCES = Tolerances(
    default=Tolerance("*", abs=1e-6),
    rules=(Tolerance("evaluate.*chamfer*", abs=0.05, rel=0.1), Tolerance("render.*", abs=0.0)),
)


def test_each_metric_is_held_to_its_first_matching_rule():
    committed = {"evaluate": {"nphm": {"chamfer_mm": 1.0, "fscore": 0.5}}, "render": {"scans": 24, "landmark_mm": 1.5}}
    fresh = {"evaluate": {"nphm": {"chamfer_mm": 1.09, "fscore": 0.5000005}}, "render": {"scans": 24, "landmark_mm": 1.5 + 1e-9}}
    by_key = {d.key: d for d in compare(committed, fresh, TOLERANCES)}
    assert by_key["evaluate.nphm.chamfer_mm"].ok  # 0.09 <= max(0.05, 0.1 * 1.0)
    assert by_key["evaluate.nphm.fscore"].ok  # the default, 1e-6
    assert by_key["render.scans"].ok and not by_key["render.landmark_mm"].ok  # exact
    fresh["evaluate"]["nphm"]["chamfer_mm"] = 1.11
    assert not {d.key: d for d in compare(committed, fresh, TOLERANCES)}["evaluate.nphm.chamfer_mm"].ok


def test_timings_are_not_compared_and_a_missing_or_null_metric_fails():
    committed = {"acquire": {"seconds_per_scan": 1.0, "a": {"points_per_second": 9.0, "b": None}, "c": 1.0}}
    fresh = {"acquire": {"seconds_per_scan": 7.0, "a": {"points_per_second": 1.0, "b": 2.0}}}
    assert sorted(metric_leaves(committed["acquire"], "acquire")) == ["acquire.a.b", "acquire.c"]
    by_key = {d.key: d for d in compare(committed, fresh, TOLERANCES)}
    assert sorted(by_key) == ["acquire.a.b", "acquire.c"] and not any(d.ok for d in by_key.values())
    same = compare(committed, committed, TOLERANCES)
    assert all(d.ok for d in same)


def test_the_project_tolerance_file_loads_and_every_rule_says_why(tmp_path):
    tolerances = load_tolerances(PROJECT_ROOT / "reproducibility.yaml")
    assert tolerances.default.why and all(rule.why and rule.measured is not None for rule in tolerances.rules)
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump({"rules": []}))
    with pytest.raises(ParamsError, match="bad.yaml: not a tolerance file"):
        load_tolerances(tmp_path / "bad.yaml")


def test_the_check_passes_on_the_committed_metrics_themselves():
    """``python -m tools.check_repro`` compares the work tree's metrics/ with HEAD's; on the
    committed ones it passes (the clone CI runs in has them as committed)."""
    result = subprocess.run(
        [sys.executable, "-m", "tools.check_repro", "--metrics", "metrics"], cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=120
    )
    if "no metrics/ folder" in result.stderr:
        pytest.skip("not a git checkout with committed metrics")
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "metrics within tolerance" in result.stdout


def test_the_check_names_a_metric_out_of_tolerance_against_a_folder(tmp_path):
    """Two runs' folders compared: equal passes; one figure moved far fails, naming it."""
    reference, run = tmp_path / "reference", tmp_path / "run"
    for folder in (reference, run):
        folder.mkdir()
        (folder / "toy.json").write_text(json.dumps({"chamfer_mm": 1.0, "seconds_per_scan": 3.0}))
    command = [sys.executable, "-m", "tools.check_repro", "--metrics", str(run), "--against", str(reference)]
    same = subprocess.run(command, cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=120)
    assert same.returncode == 0 and "1 of 1 metrics within tolerance" in same.stdout, same.stdout + same.stderr
    (run / "toy.json").write_text(json.dumps({"chamfer_mm": 9.0, "seconds_per_scan": 1.0}))
    moved = subprocess.run(command, cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=120)
    assert moved.returncode == 1 and "toy.chamfer_mm: committed 1.0, this run 9.0" in moved.stdout, moved.stdout
