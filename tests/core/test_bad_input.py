"""Bad scans in a user's folder: each gets a one-line reason, the others go on."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
import yaml

from nphm_core.core.layout import Layout, ScanId
from nphm_core.core.runner import read_report
from nphm_core.core.scan_io import Scan, save_scan
from nphm_core.sources.acquire import folder_scan_ids
from nphm_core.sources.config import ScannerParams
from nphm_core.sources.expressions import expression_parameters
from nphm_core.sources.scanner import SubjectStyle, simulate_scan
from nphm_core.sources.synthetic_head import build_synthetic_head_model
from stages import acquire, backproject, landmarks, render, rigid_align

pytestmark = pytest.mark.slow


def _good_head(rng) -> Scan:
    model = build_synthetic_head_model(seed=0)
    expression, pose = expression_parameters(model, "neutral_open")
    scanner = ScannerParams(vertices=20000, yaw_deg=10, pitch_deg=5, translation_mm=20)
    scan, _ = simulate_scan(model, model.vertex_colors, np.zeros(model.num_shape), expression, pose, SubjectStyle.random(rng), scanner, rng)
    return scan


@pytest.fixture(scope="module")
def folder_run(tmp_path_factory):
    rng = np.random.default_rng(5)
    root = tmp_path_factory.mktemp("project")
    scans = root / "scans"
    head = _good_head(rng)

    def folder(subject: str, expression: str):
        path = scans / subject / expression
        path.mkdir(parents=True)
        return path

    save_scan(folder("good", "neutral_open") / "scan.ply", head)
    save_scan(folder("Zoë Smith", "neutral open") / "scan.ply", head)  # a name the layout maps to a safe id
    save_scan(folder("metres", "neutral_open") / "scan.ply", Scan(head.vertices / 1000.0, head.faces, head.vertex_colors))
    (folder("corrupt", "neutral_open") / "scan.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n\x00\x13garbage")
    (folder("empty", "neutral_open") / "scan.ply").write_bytes(b"")
    trimesh.PointCloud(head.vertices[:500]).export(folder("points", "neutral_open") / "scan.ply")
    nan_vertices = head.vertices.copy()
    nan_vertices[10] = np.nan
    save_scan(folder("nan", "neutral_open") / "scan.ply", Scan(nan_vertices, head.faces, head.vertex_colors))
    ball = trimesh.creation.icosphere(subdivisions=5, radius=90.0)
    save_scan(folder("noface", "neutral_open") / "scan.ply", Scan(np.asarray(ball.vertices), np.asarray(ball.faces), None))
    folder("missing", "smile")  # expression folder without a scan file
    (scans / "nothing").mkdir()  # subject without expression folders

    params = {
        "base": {"executor": {"workers": 1}},
        "data": {"source": "folder", "root": "scans"},
    }
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    argv = ["--params", str(root / "params.yaml"), "--root", str(root)]
    for stage in (acquire, render, landmarks, backproject, rigid_align):
        stage.main(argv)
    return Layout(root)


def _reasons(layout: Layout, stage: str) -> dict[str, str]:
    return {r.item: r.reason for r in read_report(layout, stage).records if not r.ok}


def test_the_good_scan_goes_all_the_way(folder_run):
    assert read_report(folder_run, "rigid_align").ok_items == ["Zoe_Smith/neutral_open", "good/neutral_open"]
    transform = json.loads(folder_run.transform(ScanId("good", "neutral_open")).read_text())
    assert transform["s"] == pytest.approx(0.004, rel=0.1)


@pytest.mark.parametrize(
    "item, stage, words",
    [
        ("corrupt/neutral_open", "acquire", ["corrupt", "scan.ply"]),
        ("empty/neutral_open", "acquire", ["empty", "scan.ply"]),
        ("points/neutral_open", "acquire", ["scan.ply"]),
        ("nan/neutral_open", "acquire", ["nan", "scan.ply"]),
        ("missing/smile", "acquire", ["no scan.ply or scan.obj", "missing/smile"]),
        ("nothing/-", "acquire", ["no expression folders", "nothing"]),
        ("noface/neutral_open", "landmarks", ["no face found", "rgb.png"]),
        ("metres/neutral_open", "rigid_align", ["looks like it is in m, not mm", "scan.ply"]),
    ],
)
def test_each_bad_scan_has_a_one_line_reason(folder_run, item, stage, words):
    reason = _reasons(folder_run, stage)[item]
    assert "\n" not in reason
    for word in words:
        assert word.lower() in reason.lower(), reason


def test_failures_are_skipped_downstream_with_the_reason(folder_run):
    final = {r.item: r for r in read_report(folder_run, "rigid_align").records}
    assert final["corrupt/neutral_open"].status == "skipped"
    assert final["corrupt/neutral_open"].reason.startswith("acquire: ")
    assert final["metres/neutral_open"].status == "failed"


def test_a_folder_source_declares_its_ground_truth_folder_without_truth(folder_run):
    """DVC declares data/ground_truth for every source: a folder of scans gets the folder,
    saying it holds no truth, and nothing else in it."""
    source = json.loads(folder_run.ground_truth_source().read_text())
    assert source == {"source": "folder", "has_truth": False}
    assert [p.name for p in folder_run.ground_truth_dir().iterdir()] == ["source.json"]


def test_folder_names_the_layout_cannot_hold_get_safe_ids(tmp_path):
    """Spaces and accents map to a safe id that keeps the folder; a name with nothing
    usable, or one that collides with another's id, fails alone with the reason."""
    scans = tmp_path / "scans"
    for relative in ("Zoë Smith/neutral open", "Zoe Smith/neutral_open", "???/smile", "ok/smile"):
        (scans / relative).mkdir(parents=True)
    items, failed, folders = folder_scan_ids(scans)
    assert folders == {"Zoe_Smith/neutral_open": "Zoe Smith/neutral_open", "ok/smile": "ok/smile"}
    assert sorted(str(s) for s in items) == sorted(folders)
    reasons = {record.item: record.reason for record in failed}
    assert "Zoë Smith/neutral open: its id Zoe_Smith/neutral_open is already" in reasons["Zoe_Smith/neutral_open"]
    assert "no usable id" in reasons["unnamed/smile"] and "???/smile" in reasons["unnamed/smile"]


def test_a_scan_replaced_under_the_same_name_is_acquired_again(tmp_path):
    """The folder's content, not its name, is what an acquired scan is reused for."""
    folder = tmp_path / "scans" / "a" / "neutral_open"
    folder.mkdir(parents=True)
    (folder / "scan.ply").write_bytes(b"first scan")
    before, _, _ = folder_scan_ids(tmp_path / "scans")
    (folder / "scan.ply").write_bytes(b"other scan")
    after, _, _ = folder_scan_ids(tmp_path / "scans")
    scan = ScanId("a", "neutral_open")
    assert before[scan] != after[scan]
    (folder / "scan.ply").write_bytes(b"first scan")
    assert folder_scan_ids(tmp_path / "scans")[0][scan] == before[scan]
