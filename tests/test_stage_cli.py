"""What every stage CLI does with faults: one line naming the file or key, a status."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from conftest import PROJECT_ROOT

from nphm_core.models.training import resolve_device
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.errors import ParamsError, WriteError
from nphm_core.pipeline.layout import Layout
from nphm_core.pipeline.runner import OK, ItemRecord, StageReport
from stages import acquire, evaluate, sample_sdf
from stages._common import stage_main


def test_a_stage_that_cannot_write_ends_with_one_line_and_status_1(capsys):
    @stage_main
    def main(argv=None):
        raise WriteError("/data/render/report.json: cannot write (disk full)")

    with pytest.raises(SystemExit) as stopped:
        main([])
    assert stopped.value.code == 1
    err = capsys.readouterr().err
    assert err.strip().endswith("/data/render/report.json: cannot write (disk full)") and err.count("\n") == 1


def _project(tmp_path: Path, params: dict) -> list[str]:
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    return ["--params", str(tmp_path / "params.yaml"), "--root", str(tmp_path)]


def _fails(main, argv: list[str], capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as stopped:
        main(argv)
    return stopped.value.code, capsys.readouterr().err.strip()


@pytest.mark.parametrize(
    "params, words",
    [
        ({"data": {"source": "folder", "root": "no/such/folder"}}, ["params: data.root", "no/such/folder", "not a folder"]),
        ({"data": {"expressions": ["neutral_open", "grin"]}}, ["params: data.expressions", "grin"]),
    ],
)
def test_params_that_cannot_work_end_acquire_with_one_line_and_status_2(tmp_path, capsys, params, words):
    code, err = _fails(acquire.main, _project(tmp_path, {"base": {"executor": {"workers": 1}}, **params}), capsys)
    assert code == 2 and "\n" not in err and err.startswith("acquire: ")
    for word in words:
        assert word in err, err


def test_a_split_that_leaves_no_training_subject_is_a_params_error(tmp_path, capsys):
    layout = Layout(tmp_path)
    records = [ItemRecord(f"00{i}/neutral_open", OK) for i in range(2)]
    write_json(layout.report("arap_refine"), StageReport("arap_refine", records).to_json())
    code, err = _fails(sample_sdf.main, _project(tmp_path, {"split": {"held_out": 2}}), capsys)
    assert code == 2 and "\n" not in err
    assert "params: split.held_out: 2 held out, but there are only 2 subjects" in err


def test_evaluate_with_nothing_held_out_says_so_and_keeps_the_last_report(tmp_path, capsys):
    layout = Layout(tmp_path)
    write_json(layout.report("arap_refine"), StageReport("arap_refine", [ItemRecord("000/neutral_open", OK)]).to_json())
    layout.evaluation_report().parent.mkdir(parents=True)
    layout.evaluation_report().write_text("the previous report")
    code, err = _fails(evaluate.main, _project(tmp_path, {"split": {"held_out": 0}}), capsys)
    assert code == 1 and "\n" not in err and "no held-out subject" in err
    assert layout.evaluation_report().read_text() == "the previous report"
    assert not layout.metrics("evaluate").exists()


def test_a_cuda_device_that_is_not_there_is_a_params_error(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ParamsError, match=r"^params: base.device: cuda, but no CUDA device is available"):
        resolve_device("cuda")


def test_the_stages_interpreter_imports_torch_without_a_warning_and_keeps_the_users_filters():
    """``tools/python`` (every stage's command) hides the deprecation notice of dvclive's
    pynvml dependency, which torch's import would print in every stage, and nothing else."""
    env = {key: value for key, value in os.environ.items() if key != "PYTHONWARNINGS"}
    code = "import sys, torch; print(sys.warnoptions)"
    quiet = subprocess.run([str(PROJECT_ROOT / "tools/python"), "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr
    kept = subprocess.run(
        [str(PROJECT_ROOT / "tools/python"), "-c", code], env={**env, "PYTHONWARNINGS": "error::DeprecationWarning"},
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert kept.returncode == 0, kept.stderr
    assert kept.stdout.strip() == "['error::DeprecationWarning', 'ignore:The pynvml package is deprecated:FutureWarning']"


def test_a_tool_that_imports_torch_prints_its_help_alone():
    """The tools hide the same notice (``tools/__init__.py``): ``--help`` is the help text only."""
    env = {key: value for key, value in os.environ.items() if key != "PYTHONWARNINGS"}
    shown = subprocess.run(
        [sys.executable, "-m", "tools.head_model", "--help"], cwd=PROJECT_ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert shown.returncode == 0 and shown.stderr == "", shown.stderr
    assert shown.stdout.startswith("usage: python -m tools.head_model")


@pytest.mark.parametrize("command", ["fit", "sample", "interpolate"])
def test_a_tool_subcommands_help_shows_each_default_once(command, capsys):
    """Every option with a value given by default says it in ``--help``; a flag, an option
    left unset and one whose help already names its default do not repeat it."""
    from tools import head_model

    with pytest.raises(SystemExit):
        head_model.main([command, "--help"])
    shown = " ".join(capsys.readouterr().out.split())
    expected = {
        "fit": ["(default: 300)", "(default: 5000)", "(default: auto)", "(default: sequential)", "(default: 0)"],
        "sample": ["heads to draw (default: 4)", "seed of the draw (default: 0)", "at least (default: 128)"],
        "interpolate": ["both included (default: 5)"],
    }[command]
    assert all(text in shown for text in expected), shown
    assert "(default: None)" not in shown and "(default: False)" not in shown and shown.count("default: found on its render") <= 1
