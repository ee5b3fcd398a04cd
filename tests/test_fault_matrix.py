"""The fault matrix: each fault a user's data or machine can throw at the pipeline gives
one line naming the file or key and the stated exit status, and loses or stales nothing
else: the good scans' outputs are byte-identical to a clean run without the faults.

Where each fault is proven (this module runs the per-scan stages on a folder that holds
every bad scan beside good ones; the rest need their own fixtures):

| fault | status | test |
|---|---|---|
| corrupt, empty, truncated, NaN, point-cloud, faceless, wrong-unit scans; an expression folder without a scan; a subject without expression folders | item fails, run goes on | here |
| scan in other axes, false colours | found on a retried view | here |
| names the layout cannot hold (``Zoë Smith/neutral open``) | safe id, original kept | here |
| a scan's content replaced under the same name | acquired again, alone | here; through DVC: ``test_pipeline_dvc`` |
| an output deleted or truncated | that item computed again | here; ``pipeline/test_runner`` |
| a split leaving no training subject, a missing ``data.root``, unknown expressions, ``cuda`` without a GPU | params, status 2 | ``test_stage_cli`` |
| a full disk under a stage, under a checkpoint write; an unwritable folder | one line naming the file, status 1, the other items kept | here (render); ``models/test_training``; ``pipeline/test_runner``, ``pipeline/test_atomic``, ``test_stage_cli`` |
| ``held_out: 0`` | status 1, the last report kept | ``test_stage_cli`` |
| a PCA refit with too few scans | that baseline fails with the reason, the rest goes on | ``models/test_pca_models``, ``evaluation/test_tune_pca`` |
| ``torchrun`` killed; two runs on one checkpoint | the trainer ends with it; the second run stops, status 1 | ``pipeline/test_process`` |
| SIGTERM or Ctrl-C to a stage or ``torchrun``; ``dvc`` killed under them; a second run of a per-scan stage | one line, status 128 + signal, workers and trainers end, finished items kept; the second run stops, status 1 | ``pipeline/test_process`` |
| kill -9 mid-stage / mid-training; a corrupt checkpoint or sample chunk | resumes to identical results; named | ``pipeline/test_runner``, ``models/test_training`` |
| artifacts' file mode | the umask's (0666 less it) | ``pipeline/test_atomic`` |
"""
from __future__ import annotations

import errno
import json
import os
import shutil

import numpy as np
import pytest
import trimesh
import yaml

from nphm_core.frontend.landmarks.views import FACING
from nphm_core.frontend.steps import read_transform
from nphm_core.geometry.angles import rotation_angle_deg
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.runner import read_report
from nphm_core.scans.scan_io import Scan, load_scan, save_scan
from nphm_core.sources.acquire import folder_scan_ids
from nphm_core.sources.config import ScannerParams
from nphm_core.sources.expressions import expression_parameters
from nphm_core.sources.scanner import SubjectStyle, simulate_scan
from stages import acquire, backproject, landmarks, render, rigid_align
from tools import inspect_scan

pytestmark = pytest.mark.slow


def _good_head(model, rng) -> Scan:
    expression, pose = expression_parameters(model, "neutral_open")
    scanner = ScannerParams(vertices=20000, yaw_deg=10, pitch_deg=5, translation_mm=20)
    scan, _ = simulate_scan(model, model.vertex_colors, np.zeros(model.num_shape), expression, pose, SubjectStyle.random(rng), scanner, rng)
    return scan


FRONT_HALF = (acquire, render, landmarks, backproject, rigid_align)


def _run_front_half(root) -> Layout:
    params = {"base": {"executor": {"workers": 1}}, "data": {"source": "folder", "root": "scans"}}
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    argv = ["--params", str(root / "params.yaml"), "--root", str(root)]
    for stage in FRONT_HALF:
        stage.main(argv)
    return Layout(root)


def _outputs(layout: Layout, scan: ScanId) -> dict[str, bytes]:
    """Every artifact of one scan (records hold times: left out), by stage and name."""
    return {
        f"{stage.__name__}/{path.name}": path.read_bytes()
        for stage in FRONT_HALF
        for path in sorted(layout.scan_dir(stage.__name__.rsplit(".", 1)[1], scan).glob("*"))
        if path.name != "record.json"
    }


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory, synthetic_head):
    """The good scan alone, without any of the faults beside it."""
    root = tmp_path_factory.mktemp("clean")
    save_scan(root / "scans" / "good" / "neutral_open" / "scan.ply", _good_head(synthetic_head, np.random.default_rng(5)))
    return _run_front_half(root)


@pytest.fixture(scope="module")
def folder_run(tmp_path_factory, synthetic_head):
    rng = np.random.default_rng(5)
    root = tmp_path_factory.mktemp("project")
    scans = root / "scans"
    head = _good_head(synthetic_head, rng)

    def folder(subject: str, expression: str):
        path = scans / subject / expression
        path.mkdir(parents=True)
        return path

    save_scan(folder("good", "neutral_open") / "scan.ply", head)
    # The same head in a z-up frame with the face towards -y (Blender's convention).
    save_scan(folder("zup", "neutral_open") / "scan.ply", Scan(head.vertices @ FACING["-y"], head.faces, head.vertex_colors))
    # False colours (height mapped to a rainbow), as some scanners' confidence maps are.
    height = (head.vertices[:, 1] - head.vertices[:, 1].min()) / np.ptp(head.vertices[:, 1])
    rainbow = (255 * np.stack([height, np.abs(np.sin(6 * height)), 1 - height], axis=1)).astype(np.uint8)
    save_scan(folder("falsecolour", "neutral_open") / "scan.ply", Scan(head.vertices, head.faces, rainbow))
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
    (scans / "alias").symlink_to(scans / "good")  # a second name for a subject
    elsewhere = root / "elsewhere"
    elsewhere.mkdir()
    folder("outside", "smile")
    (scans / "outside" / "neutral_open").symlink_to(elsewhere)  # an expression folder out of data.root

    return _run_front_half(root)


def _reasons(layout: Layout, stage: str) -> dict[str, str]:
    return {r.item: r.reason for r in read_report(layout, stage).records if not r.ok}


def test_the_good_scan_goes_all_the_way(folder_run):
    assert read_report(folder_run, "rigid_align").ok_items == [
        "Zoe_Smith/neutral_open", "falsecolour/neutral_open", "good/neutral_open", "zup/neutral_open",
    ]  # fmt: skip
    transform = json.loads(folder_run.transform(ScanId("good", "neutral_open")).read_text())
    assert transform["s"] == pytest.approx(0.004, rel=0.1)


def test_the_good_scan_is_byte_identical_to_a_run_without_the_faults(folder_run, clean_run):
    scan = ScanId("good", "neutral_open")
    faulty, clean = _outputs(folder_run, scan), _outputs(clean_run, scan)
    assert len(clean) >= 7 and faulty.keys() == clean.keys()  # the scan, the render's three files, both landmarks, the transform
    assert [name for name in clean if faulty[name] != clean[name]] == []


def _copy_without_depth(clean_run: Layout, root) -> tuple[Layout, ScanId, dict[str, bytes], list[str]]:
    """A copy of the clean project with the good scan's depth map deleted: its layout, the
    scan, its outputs before the deletion and the stage arguments."""
    shutil.copytree(clean_run.root, root)
    layout, scan = Layout(root), ScanId("good", "neutral_open")
    before = _outputs(layout, scan)
    layout.render_depth(scan).unlink()
    return layout, scan, before, ["--params", str(root / "params.yaml"), "--root", str(root)]


def test_a_deleted_output_or_a_replaced_scan_is_computed_again_alone(clean_run, tmp_path):
    """Rerun after deleting one render output, and after replacing the scan file under the
    same name: only what changed is computed; the result equals the first one."""
    layout, scan, before, argv = _copy_without_depth(clean_run, tmp_path / "rerun")
    render.main(argv)
    record = read_report(layout, "render").records[0]
    assert record.ok and _outputs(layout, scan) == before
    source = layout.root / "scans" / "good" / "neutral_open" / "scan.ply"
    moved = Scan(load_scan(source).vertices + 5.0, load_scan(source).faces, load_scan(source).vertex_colors)
    save_scan(source, moved)
    acquire.main(argv)
    assert np.allclose(load_scan(layout.scan_mesh(scan)).vertices, moved.vertices)


def test_a_full_disk_under_a_stage_is_one_line_and_status_1_and_the_rerun_finishes(clean_run, tmp_path, monkeypatch, capsys):
    """The depth map cannot be written (ENOSPC): render records the item, writes its report,
    ends with status 1 naming the file; with space again the rerun gives the same outputs."""
    layout, scan, before, argv = _copy_without_depth(clean_run, tmp_path / "full")
    real_replace = os.replace

    def no_space_for_depth(source, target):
        if str(target).endswith("depth.npy"):
            raise OSError(errno.ENOSPC, "No space left on device")
        real_replace(source, target)

    monkeypatch.setattr(os, "replace", no_space_for_depth)
    with pytest.raises(SystemExit) as stopped:
        render.main(argv)
    monkeypatch.setattr(os, "replace", real_replace)
    message = capsys.readouterr().err.strip().splitlines()[-1]
    assert stopped.value.code == 1
    assert message.startswith("render: 1 of 1 items could not be written, the first: ")
    assert f"{layout.render_depth(scan).relative_to(layout.root)}: cannot write (disk full)" in message
    render.main(argv)
    assert read_report(layout, "render").records[0].ok and _outputs(layout, scan) == before


@pytest.mark.parametrize(
    "item, stage, words",
    [
        ("corrupt/neutral_open", "acquire", ["corrupt", "scan.ply"]),
        ("empty/neutral_open", "acquire", ["empty", "scan.ply"]),
        ("points/neutral_open", "acquire", ["scan.ply"]),
        ("nan/neutral_open", "acquire", ["nan", "scan.ply"]),
        ("missing/smile", "acquire", ["no scan.ply or scan.obj", "missing/smile"]),
        ("nothing/-", "acquire", ["no expression folders", "nothing"]),
        ("noface/neutral_open", "landmarks", ["no face found", "scan.ply", "24 retried views"]),
        ("metres/neutral_open", "rigid_align", ["looks like it is in m, not mm", "(from data.root/metres/neutral_open/scan.ply)"]),
        ("alias/neutral_open", "acquire", ["which is acquired as", "good/neutral_open"]),
        ("outside/neutral_open", "acquire", ["refused, a symbolic link out of data.root"]),
    ],
)
def test_each_bad_scan_has_a_one_line_reason(folder_run, item, stage, words):
    reason = _reasons(folder_run, stage)[item]
    assert "\n" not in reason
    for word in words:
        assert word.lower() in reason.lower(), reason


def test_a_scan_in_other_axes_is_found_on_a_retried_view_and_aligned_like_the_upright_one(folder_run):
    """z up, face towards -y: the landmarks come from the colourless view facing -y, and the
    similarity is the upright scan's composed with the change of axes."""
    found = json.loads(folder_run.landmarks_2d(ScanId("zup", "neutral_open")).read_text())
    assert found["view"]["facing"] == "-y" and found["view"]["retried"] and found["confidence"] >= 0.75
    assert folder_run.retried_view(ScanId("zup", "neutral_open"), "depth.npy").exists()
    upright = read_transform(folder_run, ScanId("good", "neutral_open"))
    turned = read_transform(folder_run, ScanId("zup", "neutral_open"))
    relative = turned.rotation @ (upright.rotation @ FACING["-y"]).T
    angle = rotation_angle_deg(relative)
    # Without colours the smooth synthetic brows and eyelids place those landmarks closer
    # together (scale +11 % on this head): the axes are recovered, the size less well.
    assert angle < 2.0 and turned.scale == pytest.approx(upright.scale, rel=0.15)
    kept = json.loads(folder_run.landmarks_2d(ScanId("good", "neutral_open")).read_text())["view"]
    assert kept == {"facing": "+z", "colours": True, "turns": 0, "tried": 1, "retried": False}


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
    assert "Zoë Smith/neutral open: its id Zoe_Smith/neutral_open is already" in reasons["Zoe_Smith/neutral_open_2"]
    assert "no usable id" in reasons["unnamed/smile"] and "???/smile" in reasons["unnamed/smile"]


def test_subject_and_expression_folders_may_be_links_inside_the_root(tmp_path):
    """A linked folder is acquired from where it leads, a second name for a listed folder
    fails naming both, and an expression folder linking out of the root is refused."""
    scans = tmp_path / "scans"
    for relative in ("store/2024/ann/neutral", "bob/neutral"):
        (scans / relative).mkdir(parents=True)
        (scans / relative / "scan.ply").write_bytes(relative.encode())
    (scans / "ann").symlink_to(scans / "store/2024/ann")
    (scans / "bob/smile").symlink_to(scans / "bob/neutral")
    (scans / "bob/out").symlink_to(tmp_path)
    items, failed, folders = folder_scan_ids(scans)
    assert folders["ann/neutral"] == "store/2024/ann/neutral" and folders["bob/neutral"] == "bob/neutral"
    reasons = {record.item: record.reason for record in failed}
    assert "bob/smile" not in folders and "acquired as" in reasons["bob/smile"] and "bob/neutral" in reasons["bob/smile"]
    assert "refused, a symbolic link out of data.root" in reasons["bob/out"]
    (scans / "cy/neutral").mkdir(parents=True)
    (scans / "cy/neutral/scan.ply").symlink_to(scans / "bob/neutral/scan.ply")  # a second name for a scan file
    (scans / "all").symlink_to(scans)
    items, failed, folders = folder_scan_ids(scans)
    reasons = {record.item: record.reason for record in failed}
    assert "cy/neutral" not in folders and "which is acquired as" in reasons["cy/neutral"]
    assert reasons["all/-"].endswith("a link to data.root itself; refused") and not any(item.startswith("all/") and item != "all/-" for item in reasons)
    (scans / "store/2024/ann/neutral/scan.ply").write_bytes(b"another scan")
    assert folder_scan_ids(scans)[0][ScanId("ann", "neutral")] != items[ScanId("ann", "neutral")]


def test_failures_of_entries_sharing_an_id_keep_both_reasons_in_one_line_each(tmp_path):
    scans = tmp_path / "scans"
    for relative in ("!!/smile", "!!!/smile", "ok/smile"):
        (scans / relative).mkdir(parents=True)
    os.mkfifo(scans / "ok" / "odd\nname")
    _, failed, folders = folder_scan_ids(scans)
    items = [record.item for record in failed]
    assert len(items) == len(set(items)) and {"unnamed/smile", "unnamed/smile_2"} <= set(items), items
    assert all("\n" not in record.reason for record in failed) and folders == {"ok/smile": "ok/smile"}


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


def test_inspect_takes_folder_names_says_why_a_subject_folder_failed_and_refuses_unknown_scans(folder_run, capsys):
    root = ["--root", str(folder_run.root)]
    inspect_scan.main(["Zoë Smith/neutral open", *root])  # the folder's own name: its safe id is inspected
    assert capsys.readouterr().out.startswith("scan Zoe_Smith/neutral_open")
    inspect_scan.main(["nothing", *root])
    assert "subject nothing: acquire: failed - " in capsys.readouterr().out
    inspect_scan.main(["nothing/-", *root])  # the form a report lists it in
    assert "subject nothing: acquire: failed - " in capsys.readouterr().out
    inspect_scan.main(["alias/neutral_open", *root])  # failed as the folder was listed: no folder of its own
    assert "scan alias/neutral_open: acquire: failed - " in capsys.readouterr().out
    with pytest.raises(SystemExit) as stopped:
        inspect_scan.main(["nosuch/x", *root])
    assert stopped.value.code == 2 and "inspect: no scan 'nosuch/x'" in capsys.readouterr().err
