"""The trained model as a tool: load and save a model folder that travels, sample codes,
mesh at any resolution, interpolate, transfer an expression.

The identity network is the toy one of ``toy_training`` (spheres), trained briefly; the
expression network is a small untrained one (its deformation is small and smooth).
"""

from __future__ import annotations

import copy
import json
import os
import shutil

import numpy as np
import pytest
import torch
import trimesh
from conftest import PROJECT_ROOT, random_rotation, returns_within
from toy_training import identity_trainer, sphere_project

from nphm_core.api import DepthMap, HeadModel
from nphm_core.api.head_model import lattice_for
from nphm_core.api.observations import as_scan, observation_files, observation_points, read_observation
from nphm_core.evaluation.config import EvaluateFitParams
from nphm_core.frontend.landmarks.calibration import LandmarkCalibration
from nphm_core.frontend.steps import read_rgb
from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.geometry.similarity import Similarity
from nphm_core.geometry.surface_metrics import sample_surface
from nphm_core.models.config import ExpressionModelParams
from nphm_core.models.expression_network import ExpressionNetwork
from nphm_core.models.identity_model import sdf_function
from nphm_core.models.marching import extract_mesh_dense
from nphm_core.pipeline.errors import ParamsError, ScanError
from nphm_core.scans.render import RenderParams, frontal_camera, render_scan
from nphm_core.scans.scan_io import Scan, load_scan
from tools import head_model


@pytest.fixture(scope="module")
def toy_model(tmp_path_factory) -> HeadModel:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("api_spheres")
    layout, subjects = sphere_project(root)
    trainer, objective, _ = identity_trainer(layout, subjects, root / "work", steps=150)
    trainer.run(objective)
    torch.manual_seed(0)
    expression = ExpressionNetwork(
        ExpressionModelParams(expression_dim=4, identity_dim=3, hidden=16, layers=3, skip_layer=2),
        trainer.network.identity_features(trainer.codes.weight[:1].detach()).shape[1],
    )
    codes = torch.randn(6, 4, generator=torch.Generator().manual_seed(1)) * 0.1
    bounds = np.array([[-0.6, -0.6, -0.6], [0.6, 0.6, 0.6]], dtype=np.float32)  # the spheres, radius <= 0.42, and room
    model = HeadModel(
        trainer.network, trainer.codes.weight.detach().clone(), [s.subject for s in subjects], bounds,
        expression, codes, [f"{i}/smile" for i in range(6)], {"model": "toy"},
    )  # fmt: skip
    yield model
    torch.set_num_threads(threads)


@pytest.mark.parametrize("resolution", [2, 17, 20, 33, 50, 64, 100, 129, 256, 300, 1000])
def test_any_resolution_gets_a_coarse_to_fine_lattice_of_at_least_that_size(resolution):
    fine, coarse = lattice_for(resolution)
    assert fine >= resolution and fine - resolution <= max(2, resolution // 16)
    if resolution >= 33:
        levels = np.log2((fine - 1) / (coarse - 1))
        assert coarse >= 17 and levels == int(levels) and levels >= 1
    assert lattice_for(64) == (65, 17) and lattice_for(256) == (257, 17) and lattice_for(100) == (101, 26)


def test_the_coarse_to_fine_mesh_equals_the_dense_one(toy_model):
    code = toy_model.identity_codes[0]
    mesh = toy_model.mesh(code, resolution=64)
    dense = extract_mesh_dense(sdf_function(toy_model.identity, code), toy_model.bounds[0], toy_model.bounds[1], 65)
    assert len(mesh.faces) > 100 and len(mesh.faces) == len(dense.faces)
    assert np.allclose(np.sort(mesh.vertices, axis=0), np.sort(dense.vertices, axis=0), atol=1e-6)


def test_a_model_folder_travels_and_loads_to_the_same_model(toy_model, tmp_path):
    saved = toy_model.save(tmp_path / "made_here")
    assert "# Head model `made_here`" in (saved / "README.md").read_text(), "the folder carries its Markdown card"
    moved = tmp_path / "elsewhere" / "model"
    shutil.copytree(saved, moved)
    shutil.rmtree(saved)
    loaded = HeadModel.load(moved)
    points = np.random.default_rng(0).uniform(-1.2, 1.2, (500, 3)).astype(np.float32)
    identity, expression = toy_model.identity_codes[1], toy_model.expression_codes[2]
    assert np.array_equal(loaded.sdf(points, identity), toy_model.sdf(points, identity))
    assert np.array_equal(loaded.sdf(points, identity, expression), toy_model.sdf(points, identity, expression))
    assert torch.equal(loaded.identity_codes, toy_model.identity_codes) and loaded.subjects == toy_model.subjects
    assert loaded.card == {"model": "toy"} and loaded.scans == toy_model.scans
    assert loaded.landmark_calibration is None


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda card: card["bounds"].__setitem__(0, [-1e9, -1e9, -1e9]), "beyond the 4 a head fits in"),
        (lambda card: card["bounds"].__setitem__(1, [float("nan")] * 3), "bounds must be finite"),
        (lambda card: card["bounds"].__setitem__(1, [0.0, 0.0, 0.0]), "leave out"),
        (lambda card: card["identity"].pop("subjects"), "the model folder has no 'subjects'"),
        (lambda card: card["identity"]["network"].__setitem__("hidden", -3), "not a usable model folder"),
        (lambda card: card["identity"]["subjects"].append("extra"), "identity_codes is \\(4, \\d+\\), the card asks for \\(5,"),
        (lambda card: card["identity"]["subjects"].__setitem__(1, card["identity"]["subjects"][0]), "names a subject twice"),
        (lambda card: card["expression"].__setitem__("identity_features", 10**9), "but the identity network gives"),
        (lambda card: card["expression"].pop("scans"), "expression.scans must list"),
        (lambda card: card.__setitem__("landmarks", [[0.0, 0.0]]), "landmarks must be \\(68, 3\\)"),
    ],
)
def test_a_hostile_model_card_is_refused_in_one_line(toy_model, tmp_path, change, message):
    folder = toy_model.save(tmp_path / "model")
    card = json.loads((folder / "model.json").read_text())
    change(card)
    (folder / "model.json").write_text(json.dumps(card))
    with pytest.raises(ParamsError, match=message) as error:
        HeadModel.load(folder)
    assert "\n" not in str(error.value)


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


@pytest.mark.parametrize(
    "tamper, message",
    [
        (lambda folder: (folder / "weights.pt").unlink() or os.mkfifo(folder / "weights.pt"), "is a FIFO, not a regular file; refused"),
        (lambda folder: (folder / "model.json").unlink() or (folder / "model.json").symlink_to("/dev/zero"), "is a character device"),
        (lambda folder: (folder / "anchors.npz").unlink() or os.mkfifo(folder / "anchors.npz"), "is a FIFO"),
        (lambda folder: (folder / "model.json").write_text("[" * 100_000 + "]" * 100_000), "not a model card"),
        (lambda folder: torch.save(_RunsCode(), folder / "weights.pt"), "not a file of plain tensors; refused unread, nothing in it ran"),
        (lambda folder: torch.save(torch.zeros(3), folder / "weights.pt"), "holds Tensor, not the identity's state dict"),
        (lambda folder: _rewrite_weights(folder, lambda w: w.pop("expression_codes")), "expression_codes is NoneType"),
        (lambda folder: _rewrite_weights(folder, lambda w: w["identity_codes"].__setitem__(0, float("nan"))), "identity_codes is not a finite"),
        (lambda folder: _rewrite_weights(folder, lambda w: next(iter(w["identity"].values())).fill_(float("nan"))), "is not a finite tensor"),
    ],
    ids=["fifo-weights", "dev-zero-card", "fifo-anchors", "deep-json", "pickle", "one-tensor", "no-expression-codes", "nan-codes", "nan-weights"],
)
def test_a_hostile_model_folder_is_refused_in_one_line_without_running_or_blocking(toy_model, tmp_path, monkeypatch, tamper, message):
    folder = toy_model.save(tmp_path / "model")
    tamper(folder)
    monkeypatch.chdir(tmp_path)
    refused = returns_within(30, lambda: HeadModel.load(folder), ParamsError)
    assert isinstance(refused, ParamsError) and message in str(refused) and "\n" not in str(refused), refused
    assert "weights_only" not in str(refused) and not (tmp_path / "pwned").exists()


def _rewrite_weights(folder, change) -> None:
    weights = torch.load(folder / "weights.pt", weights_only=True)
    change(weights)
    torch.save(weights, folder / "weights.pt")


def test_a_model_folder_keeps_the_landmark_calibration_it_finds_landmarks_with(toy_model, tmp_path):
    offsets = np.random.default_rng(0).normal(0.0, 0.01, (68, 3))
    calibrated = copy.copy(toy_model)
    calibrated.landmark_calibration = LandmarkCalibration(None, offsets, {"colour": 0, "grey": 8})
    loaded = HeadModel.load(calibrated.save(tmp_path / "model"))
    assert loaded.landmark_calibration.colour is None and loaded.landmark_calibration.heads == {"colour": 0, "grey": 8}
    np.testing.assert_array_equal(loaded.landmark_calibration.grey, offsets)


def test_samples_follow_the_training_codes_gaussian_and_the_seed(toy_model):
    assert torch.equal(toy_model.sample_identity(3, seed=4), toy_model.sample_identity(3, seed=4))
    assert not torch.equal(toy_model.sample_identity(3, seed=4), toy_model.sample_identity(3, seed=5))
    many = toy_model.sample_expression(4000, seed=0)
    codes = toy_model.expression_codes
    assert torch.allclose(many.mean(dim=0), codes.mean(dim=0), atol=0.01)
    assert torch.allclose(many.std(dim=0), codes.std(dim=0), rtol=0.1)


def test_interpolation_ends_at_both_codes(toy_model):
    a, b = toy_model.identity_codes[0], toy_model.identity_codes[2]
    path = HeadModel.interpolate(a, b, np.linspace(0.0, 1.0, 5))
    assert path.shape == (5, len(a)) and torch.allclose(path[0], a) and torch.allclose(path[-1], b)
    assert torch.allclose(HeadModel.interpolate(a, b, 0.5), (a + b) / 2)


def test_a_transferred_expression_poses_the_other_head_where_its_posed_sdf_is_zero(toy_model):
    """The posed mesh (canonical surface carried forward) lies on the posed SDF's zero set
    (through the inverse deformation)."""
    expression, onto = toy_model.expression_codes[3], toy_model.identity_codes[2]
    posed = toy_model.transfer(expression, onto, resolution=48)
    neutral = toy_model.mesh(onto, resolution=48)
    assert len(posed.vertices) == len(neutral.vertices) and not np.allclose(posed.vertices, neutral.vertices)
    distance = np.abs(toy_model.sdf(posed.vertices[::10], onto, expression))
    assert np.median(distance) < 0.01


def _scene(html: str) -> dict:
    """The scene JSON of a viewer page."""
    start = html.index('<script id="nphm-scene" type="application/json">') + len('<script id="nphm-scene" type="application/json">')
    return json.loads(html[start : html.index("</script>", start)])


def test_a_folder_without_a_model_names_the_stage_that_makes_it(tmp_path):
    with pytest.raises(ParamsError, match=r"no trained nphm identity model .*`dvc repro train_identity` makes it$"):
        HeadModel.from_project(tmp_path)
    (tmp_path / "models" / "nphm").mkdir(parents=True)
    (tmp_path / "models" / "nphm" / "model.json").write_text("{}")
    with pytest.raises(ParamsError, match=r"makes it; or use the trained model that ships in .* \(--model-dir models/nphm\)"):
        HeadModel.from_project(tmp_path)


def test_the_cli_round_trips_a_model_folder_copied_elsewhere(toy_model, tmp_path, capsys):
    moved = tmp_path / "copied" / "model"
    shutil.copytree(toy_model.save(tmp_path / "saved"), moved)
    out = tmp_path / "out"
    head_model.main(["--model-dir", str(moved), "sample", str(out / "sampled"), "--count", "2", "--resolution", "33", "--expressions", "--html"])
    codes = json.loads((out / "sampled" / "codes.json").read_text())["heads"]
    assert sorted(codes) == ["sample_000", "sample_001"] and (out / "sampled" / "sheet.png").exists()
    page = _scene((out / "sampled" / "heads.html").read_text())  # tests/scans/test_viewer.py opens pages
    assert [panel["title"] for panel in page["panels"]] == ["sample 0 + expression", "sample 1 + expression"]
    assert torch.allclose(torch.tensor(codes["sample_001"]["identity"]), toy_model.sample_identity(2, 0)[1])
    subject = toy_model.subjects[1]
    head_model.main(["--model-dir", str(moved), "transfer", str(out / "moved"), "--identity", subject, "--expression", "3/smile", "--resolution", "33"])
    written = load_scan(out / "moved" / "head.ply")
    expected = toy_model.transfer(toy_model.expression_codes[3], toy_model.identity_codes[1], 33)
    assert np.allclose(written.vertices, expected.vertices, atol=1e-5)
    # The sheet's sources: the scan's own head with its expression, the target's neutral head.
    assert sorted(json.loads((out / "moved" / "codes.json").read_text())["heads"]) == ["head", "source", "target"]
    source = load_scan(out / "moved" / "source.ply")
    assert np.allclose(source.vertices, toy_model.mesh(toy_model.identity_codes[3], toy_model.expression_codes[3], 33).vertices, atol=1e-5)
    with pytest.raises(SystemExit) as stopped:
        head_model.main(["--model-dir", str(moved), "mesh", str(out / "none"), "--identity", "nobody"])
    assert stopped.value.code == 2
    assert capsys.readouterr().err.strip().startswith("head_model: no training subject 'nobody'; the model has 4: 000, 001")
    for bad in (["sample", str(out / "none"), "--count", "0"], ["interpolate", str(out / "none"), "--identity", "0", "--to", "1", "--steps", "0"]):
        with pytest.raises(SystemExit) as stopped:
            head_model.main(["--model-dir", str(moved), *bad])
        assert stopped.value.code == 2 and "must be 1 to 10,000 heads, got 0" in capsys.readouterr().err
    for bad in (["sample", str(out / "none"), "--count", "20000"], ["sample", str(out / "none"), "--resolution", "100000"]):
        with pytest.raises(SystemExit) as stopped:
            head_model.main(["--model-dir", str(moved), *bad])
        err = capsys.readouterr().err
        assert stopped.value.code == 2 and err.count("\n") == 1 and ("10,000 heads" in err or "2 to 1024 lattice points" in err)
    with pytest.raises(SystemExit) as stopped:
        head_model.main(["--model-dir", str(tmp_path / "no_model"), "sample", str(out / "none")])
    assert stopped.value.code == 2 and "`python -m tools.head_model save <folder>` makes one" in capsys.readouterr().err


def test_the_documented_example_runs_as_written(toy_model, tmp_path, monkeypatch):
    guide = (PROJECT_ROOT / "docs" / "model.md").read_text()
    example = guide.split("## Using the trained model", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    toy_model.save(tmp_path / "nphm_model")
    monkeypatch.chdir(tmp_path)
    exec(compile(example, "docs/model.md", "exec"), {})
    assert load_scan(tmp_path / "head.ply").vertices.shape[0] > 100


@pytest.mark.parametrize("refine_pose", [False, True])
def test_fitting_its_own_sample_gives_back_the_surface(toy_model, refine_pose):
    """A head drawn from the model, meshed, sampled and fitted again (points given in a
    'scanner' frame, mm, with the similarity): the refit surface matches the drawn one,
    brought back through the fit's own similarity (corrected or not)."""
    drawn = toy_model.sample_identity(1, seed=3)[0]
    surface = toy_model.mesh(drawn, resolution=64)
    points = sample_surface(surface.vertices, np.asarray(surface.faces), 3000, np.random.default_rng(0)).points
    to_canonical = Similarity(0.004, random_rotation(np.random.default_rng(2)), np.array([0.1, -0.2, 0.05]))
    raw = (points - to_canonical.translation) @ to_canonical.rotation / to_canonical.scale
    params = EvaluateFitParams(identity_steps=300, learning_rate=0.01, batch_points=0)
    fitted = toy_model.fit(
        raw, similarity=to_canonical, units="mm", params=params, resolution=64, refine_pose=refine_pose
    )
    assert np.median(fitted.residual_mm[0]) < 0.5
    refit = fitted.meshes[0]
    in_raw = (np.asarray(refit.vertices) - fitted.similarity.translation) @ fitted.similarity.rotation / fitted.similarity.scale
    back = np.abs(toy_model.sdf(to_canonical.apply(in_raw)[::5], drawn)).mean() * 250
    assert back < 0.5, back
    if not refine_pose:
        # Measured: residual median 0.05 mm, drawn surface to refit 0.07 mm, code 0.2 spreads away.
        # (A sphere's size is its code's or the pose's: only the fixed pose pins the code.)
        spread = toy_model.identity_codes.std(dim=0).norm()
        assert (fitted.identity - drawn).norm() < 0.5 * spread


@pytest.mark.parametrize("mode", ["identity", "joint"])
def test_a_misjudged_scale_is_corrected_by_the_fit(toy_model, mode):
    """The frontal cap of a drawn head whose similarity says it is 1.4x its size (as a
    real scan's landmarks can): with the pose refined, the fit lands on the observed
    surface in its own frame and the similarity's scale moves most of the way back;
    with the pose fixed, the codes cannot reach a head that large."""
    drawn = toy_model.sample_identity(1, seed=4)[0]
    surface = toy_model.mesh(drawn, resolution=64)
    points = sample_surface(surface.vertices, np.asarray(surface.faces), 4000, np.random.default_rng(1)).points
    points = points[points[:, 2] > 0.05]  # what a frontal depth map sees
    true = Similarity(0.004, random_rotation(np.random.default_rng(5)), np.array([0.0, 0.05, -0.1]))
    raw = (points - true.translation) @ true.rotation / true.scale
    misjudged = Similarity(1.4 * true.scale, true.rotation, 1.4 * true.translation)
    scans = raw if mode == "identity" else [raw, raw]
    params = EvaluateFitParams(identity_steps=300, expression_steps=50, learning_rate=0.01, batch_points=0)
    results = {}
    for refine_pose in (False, True):
        fitted = toy_model.fit(
            scans, similarity=misjudged, units="mm", mode=mode, params=params, resolution=48, refine_pose=refine_pose
        )
        mesh = fitted.meshes[0]
        in_raw = (np.asarray(mesh.vertices) - fitted.similarity.translation) @ fitted.similarity.rotation
        in_raw = in_raw / fitted.similarity.scale
        distance = closest_points(MeshRaycaster(in_raw, np.asarray(mesh.faces)), raw)[1]  # mm, the scan's frame
        results[refine_pose] = (float(np.median(distance)), fitted.similarity.scale / true.scale)
    # Measured (identity mode): fixed 0.68 mm at scale 1.4, refined 0.21 mm at 1.15. A
    # sphere's size is both its code's and the pose's, so the codes take part of it.
    assert results[True][0] < 0.5 and results[True][0] < 0.5 * results[False][0], results
    assert abs(results[True][1] - 1.0) < 0.5 * abs(results[False][1] - 1.0), results


def test_points_in_the_wrong_unit_or_frame_fail_with_one_line(toy_model):
    points = toy_model.mesh(toy_model.identity_codes[0], resolution=33).vertices
    raw_mm = points / 0.004
    with pytest.raises(ScanError, match=r"observation 0: spans .* taken to be in the canonical frame already, and they are not; give its landmarks or similarity"):
        toy_model.fit(raw_mm, units="mm")  # no similarity: taken as canonical, 250x too large
    with pytest.raises(ScanError, match=r"observation 0: spans .* its frame or units \(mm\) cannot be right"):
        toy_model.fit(raw_mm / 1000.0, similarity=Similarity(0.004, np.eye(3), np.zeros(3)), units="mm")
    with pytest.raises(ScanError, match=r"^person/scan.npy: spans"):  # errors name what the caller names
        toy_model.fit(raw_mm, units="mm", names=["person/scan.npy"])


def test_a_depth_maps_points_and_mesh_lie_on_the_surface_it_was_rendered_from(toy_model):
    mesh = toy_model.mesh(toy_model.identity_codes[0], resolution=33)
    scan = Scan(vertices=np.asarray(mesh.vertices) * 250.0, faces=np.asarray(mesh.faces))  # mm
    camera = frontal_camera(scan.vertices, RenderParams(width=96, height=96))
    depth = render_scan(scan, camera, shading=0.0, key_light_deg=0.0).depth
    observed = DepthMap(depth, camera)
    points = observed.points()
    assert len(points) == int((depth > 0).sum()) > 500
    raycaster = MeshRaycaster(scan.vertices, scan.faces)
    assert closest_points(raycaster, points)[1].max() < 1e-3  # mm
    triangulated = observed.mesh()
    np.testing.assert_array_equal(triangulated.vertices, points)
    # Two triangles per 2 x 2 block of seen pixels, none across the sphere's outline:
    # every triangle's centroid lies on the surface too (within the grid's chord error).
    assert len(triangulated.faces) > len(points)
    centroids = triangulated.vertices[triangulated.faces].mean(axis=1)
    assert closest_points(raycaster, centroids)[1].max() < 1.0  # mm, against a ~100 mm sphere
    with pytest.raises(ValueError, match="the camera's image"):
        DepthMap(depth[1:], camera)


def test_modes_identity_sequential_and_joint_fit_one_persons_scans(toy_model):
    """Three scans of one drawn person (neutral and two expressions), in a scanner frame:
    ``identity`` fits the first alone, ``sequential`` and ``joint`` every one; joint does
    at least as well on the posed scans as fitting them one after the other."""
    drawn = toy_model.sample_identity(1, seed=5)[0]
    expressions = toy_model.expression_codes[[1, 4]]
    neutral = toy_model.mesh(drawn, resolution=48)
    scans = [neutral] + [toy_model.pose(neutral, drawn, code) for code in expressions]
    to_canonical = Similarity(0.004, random_rotation(np.random.default_rng(4)), np.array([0.0, 0.1, -0.1]))
    rng = np.random.default_rng(0)
    raw = [
        (sample_surface(m.vertices, np.asarray(m.faces), 2000, rng).points - to_canonical.translation)
        @ to_canonical.rotation / to_canonical.scale
        for m in scans
    ]
    params = EvaluateFitParams(identity_steps=150, expression_steps=100, batch_points=500)
    alone = toy_model.fit(raw, similarity=to_canonical, mode="identity", params=params, resolution=33)
    assert len(alone.meshes) == 1 and alone.expressions == [None]
    results = {}
    for mode in ("sequential", "joint"):
        fitted = toy_model.fit(raw, similarity=to_canonical, mode=mode, params=params, resolution=48)
        assert len(fitted.meshes) == 3 and fitted.expressions[0] is None
        assert all(code is not None and code.shape == (4,) for code in fitted.expressions[1:])
        results[mode] = [float(np.median(r)) for r in fitted.residual_mm]
    # Measured: residual medians 0.093-0.095 mm sequential, 0.079-0.080 mm joint.
    assert max(max(r) for r in results.values()) < 0.3, results
    assert np.mean(results["joint"][1:]) <= 1.2 * np.mean(results["sequential"][1:]), results
    with pytest.raises(ValueError, match="mode must be one of identity, sequential, joint"):
        toy_model.fit(raw, similarity=to_canonical, mode="both")


def test_a_point_cloud_cannot_find_its_own_landmarks(toy_model):
    toy_model.landmarks = np.zeros((68, 3))
    try:
        with pytest.raises(ScanError, match="a point cloud has no surface to find landmarks on"):
            toy_model.find_landmarks(np.zeros((100, 3)))
        with pytest.raises(ValueError, match="units='auto' needs a mesh or depth map"):
            toy_model.fit(np.zeros((100, 3)), units="auto")
        mesh = toy_model.mesh(toy_model.identity_codes[0], resolution=17)
        with pytest.raises(ValueError, match="not from a similarity given; declare the units"):
            toy_model.fit(mesh, similarity=Similarity(0.004, np.eye(3), np.zeros(3)), units="auto")
    finally:
        toy_model.landmarks = None


def test_scans_of_one_file_name_get_distinct_output_names(tmp_path):
    # A pipeline's own layout: <subject>/<expression>/scan.ply, every file named alike.
    paths = [tmp_path / "006" / expression / "scan.ply" for expression in ("neutral_open", "smile")]
    assert head_model.output_names(paths) == ["neutral_open_scan", "smile_scan"]
    assert head_model.output_names([tmp_path / "a.npy", tmp_path / "b.npy"]) == ["a", "b"]
    other = [tmp_path / "x" / "neutral" / "scan.ply", tmp_path / "y" / "neutral" / "scan.ply"]
    assert head_model.output_names(other) == ["x_neutral_scan", "y_neutral_scan"]
    with pytest.raises(ParamsError, match="the same scan file is given twice"):
        head_model.output_names([paths[0], paths[0]])


def test_the_cli_fits_point_clouds_of_one_person_and_writes_them_in_their_frame(toy_model, tmp_path, capsys):
    folder = tmp_path / "model"
    toy_model.save(folder)
    drawn = toy_model.sample_identity(1, seed=6)[0]
    neutral = toy_model.mesh(drawn, resolution=33)
    rng = np.random.default_rng(1)
    scans = tmp_path / "person"
    scans.mkdir()
    for name, mesh in (("a_neutral", neutral), ("b_smile", toy_model.pose(neutral, drawn, toy_model.expression_codes[2]))):
        np.save(scans / f"{name}.npy", sample_surface(mesh.vertices, np.asarray(mesh.faces), 1500, rng).points)
    out = tmp_path / "fitted"
    head_model.main([
        "--model-dir", str(folder), "fit", str(out), str(scans), "--units", "mm", "--mode", "joint",
        "--identity-steps", "60", "--points", "1500", "--resolution", "33", "--html", "--fixed-pose",
    ])  # fmt: skip
    assert "2 fitted meshes" in capsys.readouterr().out
    panels = _scene((out / "heads.html").read_text())["panels"]
    assert [panel["title"].split(":")[0] for panel in panels] == ["a_neutral", "b_smile"]
    assert [(layer["name"], layer["kind"]) for layer in panels[1]["layers"]] == [("scan", "points"), ("fit", "mesh")]
    record = json.loads((out / "codes.json").read_text())
    assert record["mode"] == "joint" and list(record["scans"]) == ["a_neutral", "b_smile"]
    assert record["scans"]["a_neutral"]["expression"] is None and len(record["scans"]["b_smile"]["expression"]) == 4
    assert max(scan["residual_mm_median"] for scan in record["scans"].values()) < 2.0
    # No landmarks or similarity, and the pose kept: the points are canonical, so both copies coincide.
    np.testing.assert_allclose(load_scan(out / "b_smile.ply").vertices, load_scan(out / "b_smile_canonical.ply").vertices, atol=1e-6)
    # Each scan coloured by its distance to the fit (points within a few tenths of a mm:
    # blue), beside the fit in grey and the colours' scale; two scans on one row.
    sheet = read_rgb(out / "sheet.png")
    assert sheet.shape[1] == 2 * (2 * head_model.SHEET_SIZE + 64)
    scan_tile = sheet[-head_model.SHEET_SIZE :, : head_model.SHEET_SIZE].reshape(-1, 3).astype(int)
    dots = scan_tile[(scan_tile.max(axis=1) - scan_tile.min(axis=1)) > 40]
    assert len(dots) > 500 and (dots[:, 2] > dots[:, 0]).mean() > 0.9
    for bad, message in ((["--units", "auto"], "units='auto' needs a mesh"), (["--identity-steps", "0"], "at least 1")):
        with pytest.raises(SystemExit) as stopped:
            head_model.main(["--model-dir", str(folder), "fit", str(out), str(scans), *bad])
        assert stopped.value.code in (1, 2) and message in capsys.readouterr().err
    with pytest.raises(SystemExit) as stopped:
        head_model.main(["--model-dir", str(folder), "fit", str(out), str(tmp_path / "nothing.ply")])
    assert stopped.value.code == 2 and "no such scan file" in capsys.readouterr().err


def test_observations_become_scans_with_their_colours_or_stay_points():
    sphere = trimesh.creation.icosphere(subdivisions=1)
    colours = np.tile(np.array([[200, 30, 10, 255]], np.uint8), (len(sphere.vertices), 1))
    coloured = trimesh.Trimesh(sphere.vertices, sphere.faces, vertex_colors=colours, process=False)
    scan = as_scan(coloured)
    np.testing.assert_array_equal(scan.vertex_colors, colours[:, :3])
    assert as_scan(trimesh.Trimesh(sphere.vertices, sphere.faces, process=False)).vertex_colors is None
    assert as_scan(np.zeros((5, 3))) is None
    points = observation_points(coloured, 100, seed=0)
    assert points.shape == (100, 3) and np.allclose(np.linalg.norm(points, axis=1), 1.0, atol=0.2)
    assert observation_points(np.ones((50, 3)), 100, seed=0).shape == (50, 3)


def test_a_meshs_interior_shell_gives_no_points_to_fit():
    """A rig's teeth inside its head are not what a fit should reach for."""
    head = trimesh.util.concatenate(
        [trimesh.creation.icosphere(subdivisions=3, radius=1.0), trimesh.creation.icosphere(subdivisions=2, radius=0.3)]
    )
    points = observation_points(head, 2000, seed=0)
    assert len(points) == 2000 and np.linalg.norm(points, axis=1).min() > 0.95


def test_observation_files_and_points_are_checked_with_one_line_each(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ParamsError, match="empty: no scan files") as refused:
        observation_files([tmp_path / "empty"])
    assert "subfolders" not in str(refused.value)
    (tmp_path / "person" / "smile").mkdir(parents=True)
    (tmp_path / "person" / "smile" / "scan.ply").write_text("ply")
    with pytest.raises(ParamsError, match=r"person: no scan files .* its subfolders hold some \(smile/scan.ply, ...\): give those files"):
        observation_files([tmp_path / "person"])
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ParamsError, match="notes.txt: unsupported format"):
        observation_files([tmp_path / "notes.txt"])
    np.save(tmp_path / "flat.npy", np.zeros((5, 2)))
    with pytest.raises(ScanError, match=r"flat.npy: expected \(N, 3\) points, got \(5, 2\)"):
        read_observation(tmp_path / "flat.npy")
    holed = np.ones((6, 3))
    holed[[1, 4], 2] = np.nan
    np.save(tmp_path / "holed.npy", holed)
    with pytest.raises(ScanError, match=r"holed.npy: 2 of 6 points have NaN or infinite coordinates"):
        read_observation(tmp_path / "holed.npy")
    np.save(tmp_path / "b.npy", np.ones((4, 3)))
    np.save(tmp_path / "a.npy", np.ones((4, 3)))
    assert [p.name for p in observation_files([tmp_path])] == ["a.npy", "b.npy", "flat.npy", "holed.npy"]
    assert read_observation(tmp_path / "a.npy").shape == (4, 3)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs POSIX FIFOs")
def test_a_fifo_among_the_observations_is_refused_without_blocking(tmp_path):
    """A FIFO named like points (or a link to a device) in a person's folder would block
    ``np.load`` until something writes to it; it is refused in one line instead."""
    os.mkfifo(tmp_path / "points.npy")
    (tmp_path / "zeros.npy").symlink_to("/dev/zero")
    listed = observation_files([tmp_path])
    assert [path.name for path in listed] == ["points.npy", "zeros.npy"]
    for path in listed:
        with pytest.raises(ScanError, match=rf"{path.name}: not a regular file"):
            read_observation(path)
        with pytest.raises(ParamsError, match=rf"{path.name}: not a regular file"):  # given by name, not as missing
            observation_files([path])
    # a mesh whose material library is a FIFO: refused before the mesh reader opens it
    (tmp_path / "mesh").mkdir()
    (tmp_path / "mesh" / "scan.obj").write_text("mtllib scan.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    os.mkfifo(tmp_path / "mesh" / "scan.mtl")
    with pytest.raises(ScanError, match="names 'scan.mtl', which is a FIFO, not a regular file"):
        read_observation(tmp_path / "mesh" / "scan.obj")


def test_the_cli_measures_a_mesh_scans_fit_over_the_scans_footprint(toy_model, tmp_path, monkeypatch):
    """A frontal cap of one of the model's own heads, in mm, with its landmarks: the fit
    matches it over the cap (surface_match in the scan's mm) and the back of the fitted
    head, which the scan does not cover, is left out of the figures."""
    drawn = toy_model.sample_identity(1, seed=6)[0]
    head = toy_model.mesh(drawn, resolution=48)
    front = np.asarray(head.vertices)[np.asarray(head.faces)].min(axis=1)[:, 2] > 0.0
    cap = trimesh.Trimesh(np.asarray(head.vertices) * 250.0, np.asarray(head.faces)[front], process=False)  # mm
    cap.remove_unreferenced_vertices()
    marked = copy.copy(toy_model)
    marked.landmarks = np.asarray(head.vertices)[np.linspace(0, len(head.vertices) - 1, 68).astype(int)]
    folder = tmp_path / "model"
    marked.save(folder)
    np.save(tmp_path / "landmarks.npy", marked.landmarks * 250.0)
    cap.export(tmp_path / "cap.ply")
    out = tmp_path / "fitted"
    head_model.main([
        "--model-dir", str(folder), "fit", str(out), str(tmp_path / "cap.ply"), "--units", "mm", "--mode", "identity",
        "--landmarks", str(tmp_path / "landmarks.npy"), "--identity-steps", "60", "--points", "1500",
        "--resolution", "48", "--fixed-pose",
    ])  # fmt: skip
    match = json.loads((out / "codes.json").read_text())["scans"]["cap"]["surface_match"]
    assert match["normal_consistency"] > 0.98 and match["fscore_1mm"] > 0.9, match  # measured 0.999, 0.97
    assert 0.3 < match["footprint_share"] < 0.7, match  # about the front half of the closed fit

    def no_footprint(*args, **kwargs):
        raise ValueError("no sample of the fit lies over the scan's surface")

    # a fit with nothing over the scan keeps its meshes and codes; the match says why it is missing
    monkeypatch.setattr(head_model, "compare_on_footprint", no_footprint)
    head_model.main([
        "--model-dir", str(folder), "fit", str(out), str(tmp_path / "cap.ply"), "--units", "mm", "--mode", "identity",
        "--landmarks", str(tmp_path / "landmarks.npy"), "--identity-steps", "2", "--points", "500",
        "--resolution", "24", "--fixed-pose",
    ])  # fmt: skip
    record = json.loads((out / "codes.json").read_text())["scans"]["cap"]
    assert record["surface_match"] is None and "no sample of the fit" in record["surface_match_error"]
    assert (out / "cap.ply").exists()
