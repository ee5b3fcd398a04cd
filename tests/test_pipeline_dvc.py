"""End to end through `dvc repro`: registration of a tiny synthetic set against its ground
truth and what reruns when params or code change; every stage, evaluation included, on a
tiny folder of scans with no ground truth (the way users bring their own)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import PROJECT_ROOT
from scipy.spatial import cKDTree

from nphm_core.api import DepthMap, HeadModel
from nphm_core.evaluation.config import EvaluateFitParams
from nphm_core.frontend.steps import read_lifted, read_rgb, read_transform
from nphm_core.geometry.angles import rotation_angle_deg
from nphm_core.geometry.surface_metrics import sample_surface
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT
from nphm_core.pipeline.errors import ScanError
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.scans.canonical import load_canonical_scan, read_canonical_transform
from nphm_core.scans.render import Camera
from nphm_core.scans.scan_io import load_scan, save_scan
from nphm_core.sources.acquire import build_template_model
from nphm_core.sources.config import DataParams, ScannerParams
from nphm_core.sources.expressions import expression_parameters
from nphm_core.sources.scanner import SubjectStyle, simulate_scan

pytestmark = pytest.mark.slow

STAGES = ["acquire", "render", "landmarks", "backproject", "rigid_align", "flame_fit", "arap_refine"]


def _project_copy(tmp_path: Path, overrides: dict) -> Path:
    root = tmp_path / "project"
    root.mkdir()
    for name in ("nphm_core", "stages", "scans"):
        shutil.copytree(PROJECT_ROOT / name, root / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("dvc.yaml", ".dvcignore"):
        shutil.copy(PROJECT_ROOT / name, root / name)
    (root / "tools").mkdir()
    shutil.copy(PROJECT_ROOT / "tools" / "python", root / "tools" / "python")
    (root / ".venv").symlink_to(Path(sys.prefix), target_is_directory=True)  # the project's own, as `make setup` makes it
    # The viewer's sources (code deps of the stages that write pages) and its built bundle.
    shutil.copytree(PROJECT_ROOT / "viewer" / "src", root / "viewer" / "src")
    shutil.copy(PROJECT_ROOT / "viewer" / "package-lock.json", root / "viewer" / "package-lock.json")
    (root / "viewer" / "dist").symlink_to(PROJECT_ROOT / "viewer" / "dist", target_is_directory=True)
    shutil.copy(PROJECT_ROOT / "params.yaml", root / "params.yaml")
    _set_params(root, overrides)
    return root


def _run(root: Path, *args: str) -> subprocess.CompletedProcess:
    """``.venv/bin/dvc ARGS`` from a fresh shell: the venv is not on ``PATH`` (the stages'
    ``tools/python`` finds the project's interpreter)."""
    venv_bin = str(Path(sys.executable).parent)
    env = dict(os.environ, PATH=os.pathsep.join(p for p in os.environ["PATH"].split(os.pathsep) if p != venv_bin))
    env.pop("VIRTUAL_ENV", None)
    return subprocess.run(
        [str(Path(sys.executable).parent / "dvc"), *args],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )


TINY = {
    "base.executor.workers": 2,
    "data.subjects": 4,
    "data.expressions": ["neutral_open", "smile"],
    "data.scanner.vertices": 20000,
    "landmarks.calibration_heads": 2,
    "flame_fit.iterations": 120,
    "arap_refine.rounds": 2,
    "split.held_out": 1,
    "sample_sdf.face_points": 5000,
    "sample_sdf.non_face_points": 2000,
    "sample_sdf.pairs_per_scan": 2000,
    "sample_sdf.posed_face_points": 2000,
    "sample_sdf.posed_non_face_points": 500,
    "nphm.identity.anchors": 12,
    "nphm.identity.hidden": 16,
    "npm.identity.hidden": 32,
    "nphm.expression.hidden": 32,
    "npm.expression.hidden": 32,
    "imface.expression.hidden": 32,
    "train_identity.optimiser.steps": 6,
    "train_identity.optimiser.checkpoint_every": 3,
    "train_identity.batch_subjects": 2,
    "train_identity.mesh_resolution": 33,
    "train_identity.metric_points": 2000,
    "train_identity.previews": 1,
    "train_expression.optimiser.steps": 6,
    "train_expression.batch_scans": 4,
    "tune_pca.validation_subjects": 1,
    "tune_pca.regularisation_grid": [0.1, 10.0],
    "tune_pca.metric_points": 2000,
    "evaluate.points": 2000,
    "evaluate.min_points": 500,
    "evaluate.metric_points": 5000,
    "evaluate.mesh_resolution": 33,
    "evaluate.fit.identity_steps": 5,
    "evaluate.fit.expression_steps": 3,
}
REGISTRATION = {**TINY, "data.subjects": 3}
"""Registration alone needs no split: three subjects, six scans."""
TRAINING = [
    "sample_sdf",
    "train_pca",
    "train_identity",
    "train_identity_npm",
    "train_expression",
    "train_expression_npm",
    "train_expression_imface",
]


def _git(root: Path, *args: str) -> None:
    subprocess.run(["git", *args], cwd=root, env=GIT_IDENTITY, check=True, capture_output=True, timeout=120)


GIT_IDENTITY = {
    **os.environ,
    "GIT_AUTHOR_NAME": "test", "GIT_AUTHOR_EMAIL": "test@example.com",
    "GIT_COMMITTER_NAME": "test", "GIT_COMMITTER_EMAIL": "test@example.com",
}  # fmt: skip


@pytest.mark.longest
def test_dvc_repro_registration_on_tiny_synthetic_set(tmp_path):
    root = _project_copy(tmp_path, REGISTRATION)
    _git(root, "init", "-q")
    assert _run(root, "init", "-q").returncode == 0
    result = _run(root, "repro", "arap_refine")
    assert result.returncode == 0, result.stderr[-3000:]
    for stage in STAGES:
        assert f"Running stage '{stage}'" in result.stdout + result.stderr
        metrics = json.loads((root / "metrics" / f"{stage}.json").read_text())
        assert metrics.get("seconds_per_scan", metrics.get("seconds_per_subject")) > 0
    landmarks = json.loads((root / "metrics/landmarks.json").read_text())
    assert landmarks["scans"] == 6 and landmarks["detection_rate"] >= 0.75
    rigid = json.loads((root / "metrics/rigid_align.json").read_text())
    assert rigid["rotation_error_deg_median"] < 5.0
    assert rigid["scale_error_pct_median"] < 8.0
    transform = json.loads((root / "data/rigid_align/000/smile/transform.json").read_text())
    assert transform["s"] == pytest.approx(0.004, rel=0.1)
    flame = json.loads((root / "metrics/flame_fit.json").read_text())
    arap = json.loads((root / "metrics/arap_refine.json").read_text())
    assert flame["correspondence_error_mm_median"] < 3.0
    assert arap["scan_to_registration_mm_median"] < flame["scan_to_model_mm_median"]
    assert (root / "data/arap_refine/topology.npz").exists()

    # A second copy of the project, run later in another folder, writes the same bytes:
    # every output has the same DVC hash (what a shared cache and `dvc pull` rely on).
    (tmp_path / "twin").mkdir()
    twin = _project_copy(tmp_path / "twin", REGISTRATION)
    assert _run(twin, "init", "--no-scm", "-q").returncode == 0
    twin_run = _run(twin, "repro", "arap_refine")
    assert twin_run.returncode == 0, twin_run.stderr[-3000:]
    assert _output_hashes(twin) == _output_hashes(root) and len(_output_hashes(root)) == 2 * len(STAGES) + 1

    # Nothing changed: DVC runs nothing but the folder listing.
    again = _run(root, "repro", "arap_refine")
    assert again.returncode == 0 and _recomputed(again) == []

    # Executor settings change no result: nothing is out of date, nothing reruns.
    _set_params(root, {"base.executor.workers": 1})
    assert _changed_stages(root, "arap_refine") == set()
    unchanged = _run(root, "repro", "arap_refine")
    assert unchanged.returncode == 0 and _recomputed(unchanged) == []

    # One stage's params changed: that stage and every stage after it rerun, none before it.
    _set_params(root, {"rigid_align.inlier_mm": 7.5})
    partial = _run(root, "repro", "arap_refine")
    assert partial.returncode == 0, partial.stderr[-2000:]
    ran = _recomputed(partial)
    assert ran == ["rigid_align", "flame_fit", "arap_refine"], ran

    # Forced to run again, acquire reuses every scan: none is simulated again.
    forced = _run(root, "repro", "--force", "--single-item", "acquire")
    assert forced.returncode == 0, forced.stderr[-2000:]
    assert "reusing 6 finished items, running 0" in forced.stdout + forced.stderr

    # Over to a folder of scans and back, as the README says: the experiment's results and
    # the committed ones both come back from DVC's cache, nothing recomputed.
    _git(root, "add", "-A")
    _git(root, "commit", "-q", "-m", "synthetic")
    committed = {path: path.read_bytes() for path in sorted((root / "data/rigid_align").rglob("transform.json"))}
    folder = tmp_path / "their scans"
    for scan in ("000/neutral_open", "000/smile", "001/neutral_open"):
        (folder / scan).mkdir(parents=True)
        shutil.copy(root / "data/acquire" / scan / "scan.ply", folder / scan / "scan.ply")
    other = _run(root, "exp", "run", "-n", "theirs", "-S", "data.source=folder", "-S", f"data.root={folder}", "arap_refine")
    assert other.returncode == 0, other.stderr[-3000:]
    assert json.loads((root / "metrics/acquire.json").read_text())["scans"] == 3
    # The three scans (one whole subject's expression set) the folder lacks left every
    # stage's output: no file of theirs stays to be hashed, read by a metric or passed on.
    theirs = ["000/neutral_open", "000/smile", "001/neutral_open"]
    for stage in STAGES:
        kept = sorted(str(p.parent.relative_to(root / "data" / stage)) for p in (root / "data" / stage).rglob("record.json"))
        assert kept == (["000", "001"] if stage == "flame_fit" else theirs), (stage, kept)
    fitted = sorted(str(p.parent.relative_to(root / "data/flame_fit")) for p in (root / "data/flame_fit").glob("*/*/flame.ply"))
    assert fitted == theirs, fitted
    assert json.loads((root / "metrics/flame_fit.json").read_text())["fitted_scans"] == 3
    back = subprocess.run(
        ["git", "checkout", "params.yaml", "dvc.lock", "metrics"], cwd=root, env=GIT_IDENTITY, capture_output=True, timeout=120
    )
    assert back.returncode == 0, back.stderr
    restored = _run(root, "checkout", "--with-deps", "arap_refine")  # only these stages ran here
    assert restored.returncode == 0, restored.stderr[-2000:]
    assert {path: path.read_bytes() for path in sorted((root / "data/rigid_align").rglob("transform.json"))} == committed
    assert _changed_stages(root, "arap_refine") == set()
    # `exp apply` checks out every stage: here the training stages never ran, so it names
    # them as missing; the stages that ran come back, as after a full run everything does.
    applied = _run(root, "exp", "apply", "theirs")
    assert not [stage for stage in STAGES if f"data/{stage}\n" in applied.stderr], applied.stderr[-2000:]
    assert _run(root, "checkout", "--with-deps", "arap_refine").returncode == 0
    assert json.loads((root / "metrics/acquire.json").read_text())["scans"] == 3
    assert _changed_stages(root, "arap_refine") == set()


def _write_scan_folder(folder: Path, subjects: int, expressions: list[str]) -> None:
    """Scans from the synthetic head through the simulated scanner, laid out as the NPHM
    release does (``<subject>/<000..>/scan.ply``), with no ground truth anywhere."""
    model = build_template_model(DataParams(), PROJECT_ROOT, seed=0)
    scanner = ScannerParams(vertices=20000)
    for subject in range(subjects):
        subject_rng = np.random.default_rng([7, subject])
        shape = subject_rng.normal(0.0, 1.0, model.num_shape)
        style = SubjectStyle.random(subject_rng)
        for position, name in enumerate(expressions):
            rng = np.random.default_rng([7, subject, position])
            expression, pose = expression_parameters(model, name, rng.uniform(0.8, 1.1))
            scan, _ = simulate_scan(model, model.vertex_colors, shape, expression, pose, style, scanner, rng)
            save_scan(folder / f"person_{subject}" / f"{position:03d}" / "scan.ply", scan)
    (folder / "no_scans_yet").mkdir()  # a subject folder without expression folders


@pytest.mark.skipif(not Path("/dev/zero").exists() or not hasattr(os, "mkfifo"), reason="needs /dev/zero and POSIX FIFOs")
def test_dvc_repro_acquire_refuses_a_fifo_and_a_link_to_dev_zero_in_the_folder(tmp_path):
    scans = tmp_path / "scans"
    _write_scan_folder(scans, 2, ["neutral_open"])
    (scans / "person_1" / "zero").mkdir()
    (scans / "person_1" / "zero" / "scan.ply").symlink_to("/dev/zero")
    (scans / "person_1" / "fifo").mkdir()
    os.mkfifo(scans / "person_1" / "fifo" / "scan.ply")
    root = _project_copy(tmp_path, {**FOLDER, "data.root": str(scans)})
    assert _run(root, "init", "--no-scm", "-q").returncode == 0
    result = _run(root, "repro", "acquire")  # _run's timeout ends a hang as a failure
    assert result.returncode == 0, result.stderr[-3000:]
    logged = result.stdout + result.stderr
    assert "person_1/zero/scan.ply: refused, a symbolic link out of data.root (to /dev/zero)" in logged
    assert "person_1/fifo/scan.ply: refused, a FIFO, not a file" in logged
    acquired = json.loads((root / "metrics/acquire.json").read_text())
    assert acquired["scans"] == 5 and acquired["failed"] == 3, acquired  # and the subject with no expression folder
    report = json.loads((root / "data/acquire/report.json").read_text())
    assert {"person_0/000", "person_1/000"} <= {item["item"] for item in report["items"] if item["status"] == "ok"}


def _chamfer_mm(vertices: np.ndarray, faces: np.ndarray, target: np.ndarray) -> float:
    """Symmetric mean nearest-neighbour distance (mm) between a mesh's surface samples and points."""
    samples = sample_surface(vertices, faces, 20000, np.random.default_rng(0)).points
    there = cKDTree(target).query(samples)[0].mean()
    back = cKDTree(samples).query(target)[0].mean()
    return float(there + back) / 2 * MM_PER_CANONICAL_UNIT


def _to_raw(similarity, points: np.ndarray) -> np.ndarray:
    """(N, 3) points mapped back through a raw -> canonical similarity."""
    return (points - similarity.translation) @ similarity.rotation / similarity.scale


def _api_fit_matches_evaluate(root: Path, scan: ScanId) -> None:
    layout = Layout(root)
    model = HeadModel.from_project(root, "nphm")
    canonical = np.load(layout.evaluation_input(scan))["points"]
    frame = read_canonical_transform(layout, scan)
    raw_points = _to_raw(frame, canonical)  # scanner frame, mm
    raw_landmarks, _ = read_lifted(layout, scan)
    params = EvaluateFitParams(**yaml.safe_load((root / "params.yaml").read_text())["evaluate"]["fit"])
    # The pose kept as the landmarks give it: evaluate's protocol, to compare with.
    fitted = model.fit(raw_points, landmarks=raw_landmarks, units="mm", params=params, resolution=33, refine_pose=False)
    transform = read_transform(layout, scan)
    assert np.allclose(fitted.similarity.rotation, transform.rotation, atol=1e-9), "the API aligns by landmarks, as rigid_align"
    scan_points = load_canonical_scan(layout, scan).vertices
    evaluated = load_scan(layout.evaluation_mesh(scan, "nphm"))
    # The API's mesh is in its landmark frame: compared in the pipeline's canonical frame.
    api_vertices = frame.apply(_to_raw(fitted.similarity, fitted.meshes[0].vertices))
    through_api = _chamfer_mm(api_vertices, np.asarray(fitted.meshes[0].faces), scan_points)
    through_evaluate = _chamfer_mm(evaluated.vertices, evaluated.faces, scan_points)
    assert abs(through_api - through_evaluate) <= 0.1 * through_evaluate, (through_api, through_evaluate)
    with pytest.raises(ScanError, match="looks like it is in m, not mm as units= says"):
        model.fit(raw_points / 1000.0, landmarks=raw_landmarks / 1000.0, units="mm", params=params)
    with pytest.raises(ScanError, match=r"observation 0: spans .* taken to be in the canonical frame already, and they are not"):
        model.fit(raw_points, units="mm", params=params)  # a point cloud with neither landmarks nor a similarity
    _api_front_half_matches_the_stages(model, layout, scan, transform, params)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return rotation_angle_deg(a @ b.T)


def _api_front_half_matches_the_stages(model, layout: Layout, scan: ScanId, transform, params) -> None:
    """The raw scan mesh and the render stage's depth map (with its colours), fitted with
    no landmarks or similarity and the pose kept as the landmarks give it, find their
    own: the similarity is rigid_align's."""
    raw = load_scan(layout.scan_mesh(scan))
    from_mesh = model.fit(raw, units="auto", mode="identity", params=params, resolution=33, refine_pose=False)
    assert _angle_deg(from_mesh.similarity.rotation, transform.rotation) < 1e-4
    assert from_mesh.similarity.scale == pytest.approx(transform.scale, rel=1e-6)
    depth = DepthMap(np.load(layout.render_depth(scan)), Camera.load(layout.camera(scan)), read_rgb(layout.render_rgb(scan)))
    from_depth = model.fit(depth, units="auto", mode="identity", params=params, resolution=33, refine_pose=False)
    # Its own frontal framing of the seen half: other pixels, landmarks within a few mm.
    assert _angle_deg(from_depth.similarity.rotation, transform.rotation) < 3.0
    assert from_depth.similarity.scale == pytest.approx(transform.scale, rel=0.05)
    assert np.median(from_depth.residual_mm[0]) < 3.0 * np.median(from_mesh.residual_mm[0]) + 1.0


def _nulls(values, path: str = "") -> list[str]:
    """The dotted keys of ``values`` (nested dicts) whose value is None."""
    if isinstance(values, dict):
        return [null for key, value in values.items() for null in _nulls(value, f"{path}.{key}")]
    return [path] if values is None else []


FOLDER = {
    **TINY,
    "data.source": "folder",
    "data.scan_units": "auto",
    "sample_sdf.canonical_expression": 0,
}


@pytest.mark.longest
def test_dvc_repro_through_evaluate_on_a_folder_of_scans_without_ground_truth(tmp_path):
    scans = tmp_path / "my scans"
    _write_scan_folder(scans, 4, ["neutral_open", "smile"])
    root = _project_copy(tmp_path, {**FOLDER, "data.root": str(scans)})
    assert _run(root, "init", "--no-scm", "-q").returncode == 0
    result = _run(root, "repro", "evaluate")
    assert result.returncode == 0, result.stderr[-3000:]
    assert json.loads((root / "data/ground_truth/source.json").read_text()) == {"source": "folder", "has_truth": False}

    # Every figure comes from the data alone: none is null for want of truth, none claims truth.
    for stage in (*STAGES, *TRAINING, "tune_pca", "evaluate"):
        metrics = json.loads((root / "metrics" / f"{stage}.json").read_text())
        assert _nulls(metrics) == [], (stage, _nulls(metrics))
        assert not {"correspondence_error_mm_median", "rotation_error_deg_median"} & set(metrics), stage
    assert json.loads((root / "metrics/acquire.json").read_text())["scans"] == 9  # and the empty subject
    landmarks = json.loads((root / "metrics/landmarks.json").read_text())
    assert landmarks["detected"] == 8 and landmarks["skipped"] == 1  # the empty subject's placeholder
    assert landmarks["detection_rate"] == 1.0 and landmarks["confidence_median"] > 0.75
    assert json.loads((root / "metrics/backproject.json").read_text())["units"] == {"mm": 8}  # estimated
    rigid = json.loads((root / "metrics/rigid_align.json").read_text())
    assert rigid["residual_mm_median"] < 5.0 and rigid["inliers_min"] >= 8
    flame = json.loads((root / "metrics/flame_fit.json").read_text())
    arap = json.loads((root / "metrics/arap_refine.json").read_text())
    assert flame["landmark_residual_mm_median"] < 5.0
    assert arap["scan_to_registration_mm_median"] < flame["scan_to_model_mm_median"] < 2.0
    assert 0.0 <= arap["face_beyond_1mm_share"] < 0.3
    manifest = json.loads((root / "data/sample_sdf/person_0/samples.json").read_text())
    assert manifest["canonical_expression"] == "000"  # position 0 among the subject's folders
    inspected = subprocess.run(
        [sys.executable, "-m", "tools.inspect_scan", "person_0/001", "--html"], cwd=root, capture_output=True, text=True, timeout=300
    )
    assert inspected.returncode == 0, inspected.stderr[-2000:]
    assert "arap_refine, from the scan alone" in inspected.stdout and "face_beyond_1mm_share" in inspected.stdout
    page = (root / "previews/inspect/person_0_001.html").read_text()
    for layer in ("scan", "landmarks detected", "landmarks on the template's convention", "FLAME fit", "registration (distance to scan)"):
        assert f'"name":"{layer}"' in page, layer

    # The model stages: supervision, baselines, the neural models, through torchrun.
    for stage in TRAINING:
        assert f"Running stage '{stage}'" in result.stdout
    identity = json.loads((root / "metrics/train_identity.json").read_text())
    assert identity["steps"] == 6 and set(identity["final_loss"]) >= {"surface", "eikonal", "anchors", "total"}
    assert identity["nphm"]["head"]["chamfer_l1_mm"] > 0 and identity["global_pca"]["head"]["chamfer_l1_mm"] > 0
    npm = json.loads((root / "metrics/train_identity_npm.json").read_text())
    assert npm["final_loss"]["anchors"] == 0.0 and npm["final_loss"]["symmetry"] == 0.0
    expression = json.loads((root / "metrics/train_expression.json").read_text())
    assert expression["scans"] == 6 and expression["held_back_error_mm_mean"] > 0
    backward = json.loads((root / "metrics/train_expression_imface.json").read_text())
    assert backward["direction"] == "backward" and set(backward["final_loss"]) == {"correspondence", "surface", "code", "total"}
    assert (root / "dvclive/train_identity/plots/metrics/loss/total.tsv").exists()
    assert (root / "previews/train_identity/samples.png").exists()
    plots = _run(root, "plots", "show", "--json")
    assert plots.returncode == 0 and "train_identity" in plots.stdout

    # Evaluation on the held-out subject: every method fitted, the metrics' exact shape. The
    # PCA fits' ridge weight was chosen on the last training subject, not the held-out one.
    tuned = json.loads((root / "metrics/tune_pca.json").read_text())
    assert tuned["validation_subjects"] == ["person_2"] and tuned["refit_subjects"] == 2
    for name in ("global_pca", "local_pca"):
        assert tuned[name]["regularisation"] in (0.1, 10.0) and tuned[name]["scans"] == 2
        assert all(value > 0 for value in tuned[name]["face_chamfer_l1_mm"].values())
    evaluation = json.loads((root / "metrics/evaluate.json").read_text())
    methods = {"nphm", "npm", "imface", "global_pca", "local_pca", "flame"}
    keys = {"chamfer_l1_mm", "normal_consistency", "fscore_1.5mm", "fscore_1mm", "fscore_5mm", "seconds_per_fit"}
    assert set(evaluation) == {"identity", "expression", "head"}
    assert set(evaluation["head"]) == {"identity", "expression"}
    for table in (evaluation["identity"], evaluation["expression"], *evaluation["head"].values()):
        assert set(table) == methods and all(set(row) == {*keys, "chamfer_l1_mm_ci95"} for row in table.values())
        assert all(row["chamfer_l1_mm"] > 0 for row in table.values()), table
        # one held-out person: the bootstrap over people has nothing to resample
        assert all(row["chamfer_l1_mm_ci95"] == [row["chamfer_l1_mm"]] * 2 for row in table.values()), table
    # `dvc metrics show` lists the headline figures alone, one row per method
    shown = _run(root, "metrics", "show")
    assert shown.returncode == 0 and max(len(line) for line in shown.stdout.splitlines()) < 120, shown.stdout
    headline = json.loads((root / "metrics/headline/nphm.json").read_text())
    assert headline["identity_face_mm"] == evaluation["identity"]["nphm"]["chamfer_l1_mm"]
    assert headline["expression_head_mm"] == evaluation["head"]["expression"]["nphm"]["chamfer_l1_mm"]
    report = (root / "reports/evaluation.md").read_text()
    assert "paper Table 2" in report and "NPHM better than NPM" in report and "person_3" in report
    assert (root / "reports/evaluation.png").exists()
    page = (root / "data/evaluate/person_3/001/view.html").read_text()
    titles = re.findall(r'"title":"([^"]*)","layers"', page)
    assert titles[0] == "input points" and titles[-1] == "scan" and len(titles) == 2 + len(methods), titles
    assert re.fullmatch(r"NPHM: \d+\.\d\d mm", titles[-2]), titles
    # What each method fitted is kept beside its mesh: the same identity code for both scans.
    fitted = {scan: json.loads((root / "data/evaluate/person_3" / scan / "nphm_codes.json").read_text()) for scan in ("000", "001")}
    assert fitted["000"]["identity"] == fitted["001"]["identity"] and len(fitted["001"]["expression"]) == 32
    assert {"identity", "expression"} <= set(json.loads((root / "data/evaluate/person_3/001/global_pca_codes.json").read_text()))
    assert {"shape", "expression", "jaw_axis_angle"} <= set(json.loads((root / "data/evaluate/person_3/000/flame_codes.json").read_text()))

    # The API fits a held-out scan's points given in the scanner frame and mm, aligned by
    # the scan's own landmarks, as evaluate did: the same surface, the same Chamfer.
    _api_fit_matches_evaluate(root, ScanId("person_3", "000"))
    _export_is_read_at_this_topologys_indices(root, tmp_path / "release")

    # Shared the DVC way: pushed to a remote and pulled into a fresh copy of the project (with
    # what git would bring: dvc.lock, metrics, reports), every output comes back, the
    # training logs too; nothing is out of date and nothing is recomputed.
    store = tmp_path / "store"
    assert _run(root, "remote", "add", "-d", "store", str(store)).returncode == 0
    pushed = _run(root, "push")
    assert pushed.returncode == 0, pushed.stderr[-2000:]
    (tmp_path / "clone").mkdir()
    clone = _project_copy(tmp_path / "clone", {**FOLDER, "data.root": str(scans)})
    shutil.copy(root / "dvc.lock", clone / "dvc.lock")
    for name in ("metrics", "reports"):
        shutil.copytree(root / name, clone / name)
    assert _run(clone, "init", "--no-scm", "-q").returncode == 0
    assert _run(clone, "remote", "add", "-d", "store", str(store)).returncode == 0
    pulled = _run(clone, "pull")
    assert pulled.returncode == 0, pulled.stderr[-2000:]
    assert (clone / "dvclive/train_identity/plots/metrics/loss/total.tsv").exists()
    assert _changed_stages(clone) == set()
    rerun = _run(clone, "repro", "evaluate")
    assert rerun.returncode == 0 and _recomputed(rerun) == [], rerun.stdout[-2000:]

    # A docstring edited in the evaluation code: only the stages that run it are out of date.
    evaluation_code = root / "nphm_core/evaluation/metrics.py"
    evaluation_code.write_text(evaluation_code.read_text().replace('"""', '"""Edited. ', 1))
    assert _changed_stages(root) == {"tune_pca", "evaluate"}

    # One scan replaced in the user's folder: the listing sees the folder change, DVC runs
    # acquire, and acquire takes that scan again and reuses the other seven.
    replaced = scans / "person_1" / "001" / "scan.ply"
    replaced.write_bytes((scans / "person_1" / "000" / "scan.ply").read_bytes())
    again = _run(root, "repro", "acquire")
    assert again.returncode == 0, again.stderr[-2000:]
    assert _ran(again) == ["scan_manifest", "acquire"], _ran(again)
    assert "reusing 7 finished items, running 1" in again.stdout + again.stderr

    # More training steps continue from the last checkpoint instead of starting over.
    _set_params(root, {"train_identity.optimiser.steps": 8})
    longer = _run(root, "repro", "--single-item", "train_identity")
    assert longer.returncode == 0, longer.stderr[-2000:]
    assert "at step 6" in longer.stdout + longer.stderr
    assert json.loads((root / "metrics/train_identity.json").read_text())["steps"] == 8


def _export_is_read_at_this_topologys_indices(root: Path, out: Path) -> None:
    """The export's landmark ids fall on each registration's landmarks (the back-projected
    ones, in NPHM space); its anchors are the trained model's; neutrals.json names each
    subject's canonical expression folder."""
    exported = subprocess.run(
        [sys.executable, "-m", "tools.export", str(out), "--numbered", "--root", str(root)],
        cwd=root, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert exported.returncode == 0, exported.stderr[-2000:]
    layout, folders = Layout(root), json.loads((out / "ids.json").read_text())["scans"]
    landmark_ids = np.load(out / "landmark_indices.npy")
    assert landmark_ids.shape == (68,) and "lm_inds_upsampled" in (out / "README.md").read_text()
    distances = []
    for folder, scan in folders.items():
        lifted, _ = read_lifted(layout, ScanId.parse(scan))
        s, rotation, t = (np.load(out / folder / f"{name}.npy") for name in ("s", "R", "t"))
        target = s * lifted @ rotation.T + t
        found = load_scan(out / folder / "registration.ply").vertices[landmark_ids]
        distances += (np.linalg.norm(found - target, axis=1) * MM_PER_CANONICAL_UNIT)[np.isfinite(target).all(axis=1)].tolist()
    assert np.median(distances) < 10.0, np.median(distances)
    anchors = np.load(layout.anchor_layout("nphm"))["vertex_ids"]
    assert np.array_equal(np.load(out / "anchor_indices.npy"), anchors)
    subjects = sorted({folder.split("/")[0] for folder in folders})
    assert json.loads((out / "neutrals.json").read_text()) == {subject: "000" for subject in subjects}


def _output_hashes(root: Path) -> dict[str, str]:
    """Every DVC-cached output of ``dvc.lock`` (path -> md5)."""
    lock = yaml.safe_load((root / "dvc.lock").read_text())["stages"]
    return {out["path"]: out["md5"] for entry in lock.values() for out in entry.get("outs", []) if out["path"].startswith(("data/", "previews/", "dvclive/"))}


def _set_params(root: Path, values: dict) -> None:
    params = yaml.safe_load((root / "params.yaml").read_text())
    for dotted, value in values.items():
        section = params
        *parents, key = dotted.split(".")
        for parent in parents:
            section = section[parent]
        section[key] = value
    (root / "params.yaml").write_text(yaml.safe_dump(params))


def _changed_stages(root: Path, *targets: str) -> set[str]:
    """The stages ``dvc status`` reports out of date (``targets`` and the stages before them);
    the folder listing, which runs every time by design, is out of date only with a change."""
    status = _run(root, "status", "--json", *(("--with-deps", *targets) if targets else ()))
    assert status.returncode == 0, status.stderr[-2000:]
    return {stage for stage, changes in json.loads(status.stdout or "{}").items() if changes != ["always changed"]}


def _recomputed(result: subprocess.CompletedProcess) -> list[str]:
    """The stages a ``dvc repro`` ran besides the folder listing (which runs every time)."""
    return [stage for stage in _ran(result) if stage != "scan_manifest"]


def _ran(result: subprocess.CompletedProcess) -> list[str]:
    """The stages a ``dvc repro`` ran, in order."""
    return [line.split("'")[1] for line in result.stdout.splitlines() if line.startswith("Running stage '")]
