import numpy as np
import pytest

from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.params import ExecutorParams
from nphm_core.pipeline.runner import run_stage
from nphm_core.scans.inspect import StageSummary, contact_sheet
from nphm_core.scans.previews import save_png
from tools import inspect_scan


def _work_ok(scan):
    return {"answer": 42}


def _work_fail(scan):
    raise ValueError("mesh has NaN vertices")


def test_inspect_lists_outputs_failures_and_writes_a_contact_sheet(tmp_path, capsys):
    layout = Layout(tmp_path)
    scan = ScanId("000", "neutral_open")
    run_stage("acquire", layout, _work_ok, "fp", ExecutorParams(workers=1), items=[scan])
    (layout.scan_dir("acquire", scan) / "scan.ply").write_bytes(b"x" * 2048)
    save_png(layout.preview("render", scan), np.full((40, 60, 3), 200, np.uint8))
    run_stage("render", layout, _work_ok, "fp", ExecutorParams(workers=1), upstream="acquire")
    run_stage("landmarks", layout, _work_fail, "fp", ExecutorParams(workers=1), upstream="render")
    inspect_scan.main([str(scan), "--root", str(tmp_path)])
    out = capsys.readouterr().out
    assert "acquire: ok" in out and "answer: 42" in out
    assert "data/acquire/000/neutral_open/scan.ply  (2.0 KiB)" in out
    assert "landmarks: failed - ValueError: mesh has NaN vertices" in out
    assert "rigid_align: not run" in out
    sheet = layout.contact_sheet(scan)
    assert sheet.exists() and f"contact sheet: {sheet}" in out


def test_inspect_refuses_a_bad_params_file_in_one_line(tmp_path, capsys):
    layout = Layout(tmp_path)
    scan = ScanId("000", "neutral_open")
    run_stage("acquire", layout, _work_ok, "fp", ExecutorParams(workers=1), items=[scan])
    (tmp_path / "params.yaml").write_text("arap_refine:\n  subdivisions: many\n")
    capsys.readouterr()  # the runner's progress bar
    with pytest.raises(SystemExit) as stopped:
        inspect_scan.main([str(scan), "--root", str(tmp_path)])
    lines = capsys.readouterr().err.strip().splitlines()
    assert stopped.value.code == 2 and len(lines) == 1
    assert lines[0].startswith("inspect: ") and "subdivisions" in lines[0], lines


def test_the_contact_sheet_wraps_into_rows_of_equal_tiles(tmp_path):
    """Five previews of different widths: two rows of three tiles, each 320 px high."""
    summaries = []
    for index, width in enumerate((60, 90, 40, 60, 120)):
        path = tmp_path / f"{index}.png"
        save_png(path, np.full((40, width, 3), 200, np.uint8))
        summaries.append(StageSummary(f"stage{index}", "ok", "", {}, [], path))
    sheet = contact_sheet(summaries)
    widest = 120 * 320 // 40
    assert sheet.shape == (2 * 320, 3 * widest, 3)
    assert contact_sheet([StageSummary("render", "not run", "", {}, [], None)]) is None
