"""``tools/bench_tables.py``: docs/benchmarks.md's tables are the ones bench/results/*.json
give, a changed figure makes the check name its table, a missing key one line naming it."""
from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import pytest
from conftest import PROJECT_ROOT

_spec = importlib.util.spec_from_file_location("bench_tables", PROJECT_ROOT / "tools" / "bench_tables.py")
bench_tables = importlib.util.module_from_spec(_spec)
sys.modules["bench_tables"] = bench_tables  # dataclasses look their module up
_spec.loader.exec_module(bench_tables)

REGISTRATION = {
    "flame_fit_seconds_per_subject": 23.967,
    "flame_fit_scans": 23,
    "arap_refine_seconds_per_scan": 5.3667,
    "registration_vertices": 31704,
    "registration_face_vertices": 24207,
    "targets": {"flame_fit_seconds_per_subject": 60, "arap_refine_seconds_per_scan": 30},
}
PAGE = "Prose before.\n\n<!-- bench-table: registration -->\nstale\n<!-- /bench-table -->\n\nProse after, 24.0 s.\n"


def results_folder(tmp_path: Path, **files: dict) -> Path:
    folder = tmp_path / "results"
    folder.mkdir(exist_ok=True)
    for name, content in files.items():
        (folder / f"{name}.json").write_text(json.dumps(content))
    return folder


def test_the_committed_page_matches_the_committed_results():
    """What ``python tools/bench_tables.py --check`` checks, in-process: every table is marked
    and as the JSON gives it (a failure here: run ``python tools/bench_tables.py``)."""
    doc = bench_tables.DOC.read_text()
    assert bench_tables.check_lines(doc, bench_tables.Results(bench_tables.RESULTS)) == []
    assert doc.count("<!-- bench-table: ") == len(bench_tables.TABLES)


def test_a_table_renders_from_its_json_and_the_prose_stays(tmp_path):
    results = bench_tables.Results(results_folder(tmp_path, registration=REGISTRATION))
    text, stale = bench_tables.regenerate(PAGE, results)
    assert stale == ["registration"]
    assert text == (
        "Prose before.\n\n<!-- bench-table: registration -->\n\n"
        "| | seconds | target |\n|---|---|---|\n"
        "| flame_fit, one subject of 23 scans | 24.0 | 60 |\n"
        "| arap_refine, per scan (31,704-vertex registration, 24,207 on the face) | 5.4 | 30 |\n"
        "\n<!-- /bench-table -->\n\nProse after, 24.0 s.\n"
    )
    assert bench_tables.regenerate(text, results) == (text, [])  # rendering again changes nothing


def test_a_changed_figure_fails_the_check_naming_the_table(tmp_path, capsys):
    """The committed page and results copied; one figure of one file changed."""
    page, folder = tmp_path / "benchmarks.md", tmp_path / "results"
    page.write_text(bench_tables.DOC.read_text())
    shutil.copytree(bench_tables.RESULTS, folder)
    arguments = ["--doc", str(page), "--results", str(folder)]
    assert bench_tables.main(["--check", *arguments]) == 0

    marching = json.loads((folder / "marching.json").read_text())
    (folder / "marching.json").write_text(json.dumps({**marching, "evaluations_dense": marching["evaluations_dense"] + 1000}))
    capsys.readouterr()
    assert bench_tables.main(["--check", *arguments]) == 1
    assert capsys.readouterr().out == (
        f"{page}: table 'model' is out of date with {folder}/identity_network.json, marching.json;"
        " run `python tools/bench_tables.py`\n"
    )
    assert page.read_text() == bench_tables.DOC.read_text()  # --check writes nothing
    assert bench_tables.main(arguments) == 0
    assert f"| {marching['evaluations_dense'] + 1000:,} |" in page.read_text()
    assert bench_tables.main(["--check", *arguments]) == 0


def test_the_check_names_a_table_whose_markers_are_gone(tmp_path):
    results = bench_tables.Results(results_folder(tmp_path, registration=REGISTRATION))
    lines = bench_tables.check_lines(PAGE, results, "benchmarks.md")
    assert "benchmarks.md: table 'frontend' has no <!-- bench-table: frontend --> markers" in lines


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ({k: v for k, v in REGISTRATION.items() if k != "registration_face_vertices"}, "registration.json: no key registration_face_vertices"),
        ({**REGISTRATION, "targets": {"flame_fit_seconds_per_subject": 60}}, "registration.json: no key targets.arap_refine_seconds_per_scan"),
        ({**REGISTRATION, "arap_refine_seconds_per_scan": None}, "registration.json: key arap_refine_seconds_per_scan is null, not a number"),
    ],
)
def test_a_missing_key_is_one_line_naming_file_and_key(tmp_path, capsys, content, message):
    page = tmp_path / "benchmarks.md"
    page.write_text(PAGE)
    folder = results_folder(tmp_path, registration=content)
    assert bench_tables.main(["--check", "--doc", str(page), "--results", str(folder)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == f"bench_tables: {folder}/{message}\n"
    assert page.read_text() == PAGE


def test_a_missing_file_is_one_line_naming_it(tmp_path, capsys):
    page = tmp_path / "benchmarks.md"
    page.write_text(PAGE)
    folder = results_folder(tmp_path)
    assert bench_tables.main(["--doc", str(page), "--results", str(folder)]) == 2
    assert capsys.readouterr().err == (
        f"bench_tables: {folder}/registration.json: no such file (key flame_fit_scans); run `make bench`\n"
    )
    assert page.read_text() == PAGE


def test_a_marker_naming_no_table_is_an_error(tmp_path):
    results = bench_tables.Results(results_folder(tmp_path, registration=REGISTRATION))
    with pytest.raises(bench_tables.TableError, match="'no-such-table': no such table"):
        bench_tables.regenerate("<!-- bench-table: no-such-table -->\n<!-- /bench-table -->\n", results)


def test_own_scans_shows_each_scan_where_they_differ(tmp_path):
    """The view and the dropped vertices of a case: one cell when both scans agree, both
    otherwise; a scan not found shows ``-`` for its figures."""

    def scan(colours: bool, dropped: int, detected: bool = True) -> dict:
        figures = {
            "landmark_error_mm_median": 2.154, "template_landmark_error_mm_median": 2.738, "flame_scan_to_model_mm_median": 0.159,
            "scan_to_registration_mm_median": 0.0344, "scan_to_registration_mm_p95": 0.1404,
        }  # fmt: skip
        view = {"view": {"facing": "+z", "colours": colours}} if detected else {}
        return {"dropped": {"clutter_vertices_dropped": dropped}, "detected": detected, **view, **(figures if detected else {})}

    cases = {"in_a_room": {"000": scan(True, 650), "001": scan(True, 650)}, "new_case": {"000": scan(False, 0), "001": scan(True, 0, False)}}
    lines = bench_tables.own_scans(bench_tables.Results(results_folder(tmp_path, own_scans={"cases": cases})))
    assert lines[2:] == [
        "| a floor 1.3 m below and a ball 1.2 m away | +z colour (650 vertices dropped) | 2.15, 2.15 (2.74, 2.74) | 0.16, 0.16 | 0.034 / 0.14, 0.034 / 0.14 |",
        "| new case | +z grey, not found | 2.15, - (2.74, -) | 0.16, - | 0.034 / 0.14, - |",
    ]


def test_the_held_out_spread_table_has_a_row_per_seed_the_median_and_the_bars(tmp_path):
    def figures(value: float) -> dict:
        keys = ("backproject_mm", "backproject_detected_mm", *bench_tables.SPREAD_FIGURES)
        return {key: value + offset for offset, key in enumerate(keys)}

    bars = {key: 3.0 for key in ("backproject_mm", "backproject_detected_mm", *bench_tables.SPREAD_FIGURES)}
    held_out = {
        "role": "held_out",
        "points": [{"source": "ict", "spread": 2.0, "seed": seed, **figures(seed / 10)} for seed in (3, 2)],
        "median_over_seeds": {"ict": {"2": figures(0.25)}},
        "bars_at_2x_on_ict": bars,
        "bars_met": {key: key != "arap_correspondence_mm" for key in bars},
    }
    lines = bench_tables.identity_spread_held_out(bench_tables.Results(results_folder(tmp_path, identity_spread_held_out=held_out)))
    assert lines[2:] == [
        "| 2 | 0.20 (1.20) | 2.20 | 3.20 | 4.20 | 5.20 |",
        "| 3 | 0.30 (1.30) | 2.30 | 3.30 | 4.30 | 5.30 |",
        "| median over 2 seeds | 0.25 (1.25) | 2.25 | 3.25 | 4.25 | 5.25 |",
        "| bar | <= 3: met (<= 3: met) | <= 3: met | <= 3: met | <= 3: met | <= 3: not met |",
    ]
    tuning = bench_tables.Results(results_folder(tmp_path, identity_spread_held_out={**held_out, "role": "tuning"}))
    with pytest.raises(bench_tables.TableError, match='identity_spread_held_out.json: key role is not "held_out"'):
        bench_tables.identity_spread_held_out(tuning)


def test_real_scans_shows_each_scan_and_a_missing_match_as_a_dash(tmp_path):
    scan = {"vertices": 47591, "colours": False, "seconds": 150.2, "residual_mm_median": 0.59, "meets_bar": False}
    match = {"chamfer_l1_mm": 4.54, "normal_consistency": 0.862, "fscore_1mm": 0.479, "footprint_share": 0.43}
    content = {
        "model": {"folder": "nphm", "source": "ict", "code_version": "f706be094d03f32a"},
        "bar": {"normal_consistency": 0.96, "fscore_1mm": 0.7},
        "scans": {"face.obj": {**scan, "surface_match": match}, "bust.ply": {**scan, "surface_match": None}},
    }
    lines = bench_tables.real_scans(bench_tables.Results(results_folder(tmp_path, real_scans=content)))
    assert "nphm (ict data, code f706be094d)" in lines[0]
    assert lines[2] == "| face.obj | 47,591 | no | 150 | 0.59 | 4.54 | 0.862 | 0.479 | 0.43 | N.C. >= 0.96 and F@1mm >= 0.7: not met |"
    assert lines[3].startswith("| bust.ply | 47,591 | no | 150 | 0.59 | - | - | - | - |")
