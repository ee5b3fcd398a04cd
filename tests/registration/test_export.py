"""Registrations in the NPHM release's layout, and the template model as FLAME files that
smplx's FLAME loads to the same surface."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import random_rotation

from nphm_core.pipeline.atomic import write_json, write_npz
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.runner import OK
from nphm_core.registration.export import export_flame, export_indices, export_release
from nphm_core.scans.scan_io import Scan, load_scan, save_scan
from nphm_core.sources.synthetic_head import build_synthetic_head_model


def test_the_release_tree_holds_each_registered_scan_and_its_similarity(tmp_path, rng):
    layout = Layout(tmp_path / "project")
    scans = [ScanId("Zoe_Smith", "neutral_open"), ScanId("Zoe_Smith", "smile"), ScanId("b", "neutral_open")]
    mesh = Scan(rng.normal(size=(10, 3)), np.array([[0, 1, 2], [2, 3, 4]]))
    rotation = random_rotation(rng)
    for scan in scans:
        for path in (layout.scan_mesh(scan), layout.flame_mesh(scan), layout.registration(scan)):
            save_scan(path, mesh)
        write_json(layout.canonical_transform(scan), {"s": 0.004, "R": rotation, "t": [1.0, 2.0, 3.0]})
    failed = ScanId("c", "neutral_open")
    items = [{"item": str(s), "status": OK} for s in scans] + [{"item": str(failed), "status": "failed"}]
    write_json(layout.report("arap_refine"), {"items": items})

    exported = export_release(layout, tmp_path / "release", numbered=True)
    assert exported == {"000/000": "Zoe_Smith/neutral_open", "000/001": "Zoe_Smith/smile", "001/000": "b/neutral_open"}
    folder = tmp_path / "release" / "000" / "001"
    assert sorted(p.name for p in folder.iterdir()) == ["R.npy", "flame.ply", "registration.ply", "s.npy", "scan.ply", "t.npy"]
    assert np.load(folder / "s.npy") == 0.004 and np.allclose(np.load(folder / "R.npy"), rotation)
    assert np.allclose(load_scan(folder / "registration.ply").vertices, mesh.vertices)
    canonical = 0.004 * mesh.vertices @ np.asarray(rotation).T + [1.0, 2.0, 3.0]
    assert np.allclose(load_scan(folder / "scan.ply").vertices, canonical, atol=1e-6), "the raw scan in the canonical frame"
    assert json.loads((tmp_path / "release" / "ids.json").read_text())["scans"] == exported
    assert sorted(export_release(layout, tmp_path / "named")) == ["Zoe_Smith/neutral_open", "Zoe_Smith/smile", "b/neutral_open"]


def test_numbered_folders_keep_the_numbers_they_already_have(tmp_path, rng):
    layout = Layout(tmp_path / "project")
    scans = [ScanId("017", "000"), ScanId("017", "012"), ScanId("42", "3")]
    mesh = Scan(rng.normal(size=(5, 3)), np.array([[0, 1, 2]]))
    for scan in scans:
        for path in (layout.scan_mesh(scan), layout.flame_mesh(scan), layout.registration(scan)):
            save_scan(path, mesh)
        write_json(layout.canonical_transform(scan), {"s": 1.0, "R": np.eye(3), "t": [0.0, 0.0, 0.0]})
    write_json(layout.report("arap_refine"), {"items": [{"item": str(s), "status": OK} for s in scans]})
    exported = export_release(layout, tmp_path / "release", numbered=True)
    assert exported == {"017/000": "017/000", "017/012": "017/012", "042/003": "42/3"}


def test_smplx_flame_loads_the_exported_model_to_the_same_posed_surface(tmp_path, rng):
    """The load docs/model.md shows, on an exported synthetic head."""
    smplx = pytest.importorskip("smplx", reason="smplx is in requirements/base.txt; this checks interop with it")
    model = build_synthetic_head_model(seed=0, num_shape=20)
    export_flame(model, tmp_path)
    flame = smplx.FLAME(
        model_path=str(tmp_path), num_betas=model.num_shape, num_expression_coeffs=model.num_expression,
        use_face_contour=False, batch_size=1,
    )  # fmt: skip
    shape, expression = rng.normal(size=model.num_shape), rng.uniform(0.0, 0.6, model.num_expression)
    pose = np.zeros(15)
    pose[0:3], pose[6:9] = [0.1, -0.2, 0.05], [0.25, 0.0, 0.0]  # global rotation, jaw opened
    as_tensor = lambda values: torch.tensor(np.asarray(values)[None], dtype=torch.float32)  # noqa: E731
    output = flame(
        betas=as_tensor(shape), expression=as_tensor(expression), global_orient=as_tensor(pose[0:3]),
        neck_pose=as_tensor(pose[3:6]), jaw_pose=as_tensor(pose[6:9]), eye_pose=as_tensor(pose[9:15]),
        transl=torch.zeros(1, 3),
    )  # fmt: skip
    ours = model.vertices(shape, expression, pose)
    assert np.abs(output.vertices[0].detach().numpy() - ours).max() < 1e-6  # metres
    inner = model.landmarks(ours)[17:]
    assert np.abs(output.joints[0, -51:].detach().numpy() - inner).max() < 1e-6


def test_a_model_larger_than_flames_blocks_is_refused(tmp_path):
    model = build_synthetic_head_model(seed=0, num_shape=20)
    wide = type(model)(**{**model.__dict__, "shapedirs": np.zeros((model.num_vertices, 3, 301 + model.num_expression)), "num_shape": 301})
    with pytest.raises(ValueError, match="301 identity"):
        export_flame(wide, tmp_path)


def test_indices_and_neutrals_are_written_for_the_exported_folders(tmp_path, rng):
    layout, out = Layout(tmp_path / "project"), tmp_path / "release"
    corners = rng.integers(0, 40, size=(68, 3))
    bary = rng.dirichlet(np.ones(3), size=68)
    write_npz(layout.registration_topology(), landmark_corners=corners, landmark_bary=bary,
              landmark_vertices=corners[np.arange(68), bary.argmax(axis=1)])  # fmt: skip
    exported = {"000/000": "Zoe/neutral_open", "000/001": "Zoe/smile", "001/000": "b/smile"}
    export_indices(layout, out, exported, {"Zoe": "neutral_open", "b": "smile", "gone": "x"}, None)
    assert np.array_equal(np.load(out / "landmark_indices.npy"), corners[np.arange(68), bary.argmax(axis=1)])
    with np.load(out / "landmark_embedding.npz") as embedding:
        assert np.array_equal(embedding["corners"], corners) and np.allclose(embedding["bary"], bary)
    assert json.loads((out / "neutrals.json").read_text()) == {"000": "000", "001": "000"}
    assert not (out / "anchor_indices.npy").exists(), "no trained model, no anchors to name"
    export_indices(layout, out, exported, {}, np.array([5, 9, 2]))
    assert np.load(out / "anchor_indices.npy").tolist() == [5, 9, 2]
