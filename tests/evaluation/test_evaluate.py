"""Evaluation pieces: the depth-map input, the metrics' shape, the report's verdicts."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import trimesh

from nphm_core.evaluation.ablations import ablation_report, ablation_runs
from nphm_core.evaluation.config import EvaluateParams
from nphm_core.evaluation.evaluate import Reconstruction, ScanTruth, compare, depth_input
from nphm_core.evaluation.metrics import EVALUATION_KEYS, evaluate_metrics, evaluation_rows
from nphm_core.evaluation.report import PAPER_EXPRESSION, PAPER_IDENTITY, _table, direction_lines, ordering_verdict
from nphm_core.evaluation.scan_pages import scan_layer, write_scan_page
from nphm_core.geometry.similarity import Similarity
from nphm_core.geometry.surface_metrics import sample_surface
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.errors import ScanError
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.runner import OK, ItemRecord, StageReport
from nphm_core.scans.scan_io import Scan, save_scan

SCAN = ScanId("000", "neutral_open")


def _sphere_scan(tmp_path, radius=0.3):
    layout = Layout(tmp_path)
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    scan = Scan(vertices=np.asarray(sphere.vertices), faces=np.asarray(sphere.faces))
    save_scan(layout.scan_mesh(SCAN), scan)
    landmarks = np.full((68, 3), np.nan)
    landmarks[30] = [0.0, 0.0, radius]
    write_json(
        layout.landmarks_3d(SCAN),
        {"points": [None if np.isnan(p[0]) else p.tolist() for p in landmarks], "units": "mm"},
    )
    identity = Similarity(1.0, np.eye(3), np.zeros(3))
    write_json(layout.canonical_transform(SCAN), identity.to_json())
    return layout, scan


def test_depth_points_lie_on_the_front_of_the_scan_with_normals_to_the_camera(tmp_path):
    layout, scan = _sphere_scan(tmp_path)
    observed = depth_input(
        layout, SCAN, scan, EvaluateParams(points=3000, min_points=100, depth_size=128), np.random.default_rng(0)
    )
    assert observed.points.shape == (3000, 3) and observed.normals.shape == (3000, 3)
    radius = np.linalg.norm(observed.points, axis=1)
    assert np.abs(radius - 0.3).max() < 2e-3  # on the facets of the icosphere
    assert observed.points[:, 2].min() > -0.05  # the front only, seen from +z
    assert np.all(observed.normals[:, 2] > 0)  # facing the camera
    np.testing.assert_allclose(observed.landmarks[30], [0.0, 0.0, 0.3])
    noisy = depth_input(
        layout,
        SCAN,
        scan,
        EvaluateParams(points=3000, min_points=100, depth_size=128, noise_mm=1.0),
        np.random.default_rng(0),
    )
    assert 0.7 < np.std(np.linalg.norm(noisy.points, axis=1) - 0.3) * 250 < 1.3


def test_too_few_depth_points_fail_the_scan_with_the_file_named(tmp_path):
    layout, _ = _sphere_scan(tmp_path)
    # A sheet seen edge-on from the camera: rays miss it or graze it.
    sheet = Scan(
        vertices=np.array([[0, -0.3, -0.3], [0, 0.3, -0.3], [0, 0.3, 0.3], [0, -0.3, 0.3]], float),
        faces=np.array([[0, 1, 2], [0, 2, 3]]),
    )
    scan = sheet
    with pytest.raises(
        ScanError, match=r"scan.ply: only \d+ valid depth points \(evaluate.min_points is 1000\)"
    ):
        depth_input(layout, SCAN, scan, EvaluateParams(), np.random.default_rng(0))


def test_a_methods_metrics_do_not_depend_on_the_methods_scored_before_it():
    """Each (scan, method) draws its metric samples from its own stream: scoring a method
    after others gives the figures it gets alone; two methods get different samples."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    rng = np.random.default_rng(0)
    truth = ScanTruth(sample_surface(vertices, faces, 3000, rng), vertices)
    face_mask = vertices[:, 2] > 0.0
    flame = Reconstruction(vertices * 1.01, faces, None, 0.0)
    other = Reconstruction(vertices * 0.98, faces, None, 0.0)

    def score(method: str, reconstruction: Reconstruction) -> dict:
        return compare(reconstruction, truth, face_mask, 3000, 0, SCAN, method)

    alone = score("flame", flame)
    score("nphm", other)
    score("npm", other)
    assert score("flame", flame) == alone
    assert score("nphm", flame) != alone


def _result(chamfer):
    region = {
        "chamfer_l1_mm": chamfer,
        "normal_consistency": 0.9,
        "fscore_1mm": 0.5,
        "fscore_1.5mm": 0.6,
        "fscore_5mm": 0.9,
    }
    return {"face": region, "head": {**region, "chamfer_l1_mm": 2 * chamfer}, "seconds_per_fit": 1.0}


def test_metrics_have_the_issue_shape_and_failed_fits_leave_the_rest_filled():
    values = {
        "scans": {
            "000/neutral_open": {
                "nphm": _result(1.0),
                "npm": {"error": "npm: checkpoint missing"},
                "global_pca": _result(3.0),
            },
            "000/smile": {
                "nphm": _result(2.0),
                "npm": {"error": "npm: checkpoint missing"},
                "global_pca": _result(4.0),
            },
        },
        "canonical_expression": "neutral_open",
    }
    report = StageReport("evaluate", [ItemRecord("000", OK, values=values)])
    metrics = evaluate_metrics(report, ["nphm", "npm", "global_pca"], seed=0)
    assert set(metrics) == {"identity", "expression", "head"}
    assert all(set(row) == {*EVALUATION_KEYS, "chamfer_l1_mm_ci95"} for row in metrics["identity"].values())
    assert metrics["identity"]["nphm"]["chamfer_l1_mm_ci95"] == [1.0, 1.0]  # one person: no spread
    assert metrics["identity"]["npm"]["chamfer_l1_mm_ci95"] is None
    assert metrics["identity"]["nphm"]["chamfer_l1_mm"] == 1.0 and metrics["expression"]["nphm"]["chamfer_l1_mm"] == 2.0
    assert metrics["head"]["identity"]["global_pca"]["chamfer_l1_mm"] == 6.0
    assert metrics["identity"]["npm"]["chamfer_l1_mm"] is None
    json.dumps(metrics)
    verdict = "\n".join(ordering_verdict(metrics, evaluation_rows(report), seed=0))
    assert "NPHM better than NPM: not measured" in verdict


def test_an_ordering_is_significant_only_when_the_people_agree():
    """Two people: NPHM beats NPM on both by 1 mm (significant: every draw agrees); NPM and
    the ImFace-style fit swap per person (not significant)."""
    scans = {}
    for person, imface in (("000", 1.5), ("001", 3.5)):
        for expression in ("neutral_open", "smile"):
            scans[f"{person}/{expression}"] = {"nphm": _result(1.0), "npm": _result(2.0), "imface": _result(imface)}
    records = [
        ItemRecord(person, OK, values={"scans": {k: v for k, v in scans.items() if k.startswith(person)}, "canonical_expression": "neutral_open"})
        for person in ("000", "001")
    ]
    report = StageReport("evaluate", records)
    methods = ["nphm", "npm", "imface"]
    metrics = evaluate_metrics(report, methods, seed=0)
    verdict = "\n".join(ordering_verdict(metrics, evaluation_rows(report), seed=0))
    assert "expression: NPHM better than NPM: holds (1.000 vs 2.000 mm; difference -1.000 to -1.000 mm: significant at 95%)" in verdict
    assert "expression: NPM better than ImFace-style (backward): holds (2.000 vs 2.500 mm; difference -1.500 to +0.500 mm: not significant at 95%)" in verdict
    assert metrics["expression"]["imface"]["chamfer_l1_mm_ci95"] == [1.5, 3.5]
    table = "\n".join(_table(metrics["expression"], PAPER_EXPRESSION, methods))
    assert "| ImFace-style (backward) | 2.500 | [1.500, 3.500] |" in table


def test_report_quotes_the_papers_imface_rows_in_mm_and_compares_the_directions():
    """ImFace* of the paper: 0.312e-2 / 0.321e-2 of its frame = 0.78 / 0.80 mm at 250 mm per unit."""
    row = {"chamfer_l1_mm": 1.5, "normal_consistency": 0.9, "fscore_1mm": 0.5, "fscore_1.5mm": 0.6, "fscore_5mm": 0.9}
    identity = "\n".join(_table({"imface": row}, PAPER_IDENTITY, ["imface"]))
    expression = "\n".join(_table({"imface": row}, PAPER_EXPRESSION, ["imface"]))
    assert "| ImFace-style (backward) | 1.500 | - |" in identity
    assert "0.312 (0.78 mm) / 0.971 / 0.883" in identity and "0.321 (0.80 mm) / 0.971 / 0.879" in expression
    metrics = {
        "expression": {"npm": {"chamfer_l1_mm": 1.6}, "imface": {"chamfer_l1_mm": 1.9}},
        "head": {"expression": {"npm": {"chamfer_l1_mm": 3.5}, "imface": {"chamfer_l1_mm": 3.4}}},
    }
    lines = "\n".join(direction_lines(metrics))
    assert "face: forward (NPM) 1.600 mm, backward (ImFace-style) 1.900 mm" in lines and "forward better by 0.300 mm" in lines
    assert "head: forward (NPM) 3.500 mm, backward (ImFace-style) 3.400 mm" in lines and "backward better by 0.100 mm" in lines
    assert direction_lines({"expression": {"npm": {"chamfer_l1_mm": 1.6}}, "head": {"expression": {}}}) == []


def test_ablation_table_reads_dvc_experiments():
    evaluations = {}

    def run(name, anchors, symmetric, chamfer):
        evaluation = {"identity": {"nphm": {"chamfer_l1_mm": chamfer, "chamfer_l1_mm_ci95": [chamfer - 0.1, chamfer + 0.1], "normal_consistency": 0.9, "fscore_1.5mm": 0.8}}}
        evaluation["head"] = {"identity": {"nphm": {"chamfer_l1_mm": 2 * chamfer}}}
        evaluations[name if name == "workspace" else name[:7]] = evaluation
        params = {"params.yaml": {"data": {"nphm": {"identity": {"anchors": anchors, "symmetric": symmetric}}}}}
        return {"rev": name if name == "workspace" else name[:7], "name": name, "data": {"params": params, "metrics": {}}}

    # The layout of `dvc exp show --json` (dvc 3): baselines, each with experiment revisions;
    # evaluate.json is read at each revision (a plain output, so not among its metrics).
    shown = [
        {
            **run("workspace", 39, True, 0.8),
            "experiments": [{"revs": [run("k12", 12, True, 1.0)]}, {"revs": [run("npm-k1", 1, False, 1.4)]}, {"revs": [run("k26", 26, True, 0.9)]}],
        }
    ]
    del evaluations["k26"]  # an experiment that stopped before evaluate
    runs = ablation_runs(shown, evaluations.get)
    assert [(r.name, r.anchors, r.symmetric) for r in runs] == [
        ("npm-k1", 1, False),
        ("k12", 12, True),
        ("workspace", 39, True),
    ]
    table = ablation_report(runs)
    assert "| k12 | 12 | yes | 1.000 | [0.900, 1.100] | 0.900 | 0.800 | 2.000 | 0.289 |" in table
    assert "| workspace | 39 | yes | 0.800 | [0.700, 0.900]" in table and "0.206 |" in table


def test_a_held_out_scans_page_titles_each_fit_with_its_face_chamfer(tmp_path):
    layout = Layout(tmp_path)
    scan_id = ScanId("000", "smile")
    sphere = trimesh.creation.icosphere(subdivisions=2)
    mesh = (np.asarray(sphere.vertices), np.asarray(sphere.faces))
    scan = Scan(vertices=mesh[0], faces=mesh[1])
    results = {"nphm": {"face": {"chamfer_l1_mm": 0.731}, "head": {"chamfer_l1_mm": 2.3}}, "npm": {"error": "npm: diverged"}}
    write_scan_page(layout, scan_id, mesh[0][:10], scan_layer(scan), {"nphm": mesh, "npm": mesh}, results)
    page = layout.evaluation_viewer(scan_id).read_text()
    assert re.findall(r'"title":"([^"]*)","layers"', page) == ["input points", "NPM", "NPHM: 0.73 mm", "scan"]
