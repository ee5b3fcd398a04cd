"""Tests of nphm_core.sources.ict: the compact npz and the kit's own layout give the same
FLAME-format model, in metres, centred, with sensible joints, weights and regions.

The data is ICT-FaceKit Light in ../shared/data/ict-facekit (outside the project tree);
tests that need it are skipped when it is absent."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ICT_DIR, ICT_NPZ

from nphm_core.scans.morphable import JOINT_NAMES, Region, load_model
from nphm_core.sources.ict import KEPT_VERTEX_COUNT, load_ict_model

ICT_KIT_SAMPLE = ICT_DIR / "original"
SAMPLE_EXPRESSIONS = ["eyeBlink_L", "jawOpen", "mouthSmile_L"]
"""The expression OBJs of the sample, in the order of the kit's vertex_indices.json."""

needs_ict_data = pytest.mark.skipif(
    not (ICT_NPZ.is_file() and ICT_KIT_SAMPLE.is_dir()),
    reason=f"ICT-FaceKit data not found at {ICT_DIR} (the shared data folder beside the project)",
)


@pytest.fixture(scope="module")
def npz_model():
    return load_ict_model(ICT_NPZ)


@pytest.fixture(scope="module")
def kit_model():
    return load_ict_model(ICT_KIT_SAMPLE)


EYEBALL_VERTICES, EYEBALL_FACES = 642, 1280  # icosphere, 3 subdivisions, one per eye


@needs_ict_data
def test_npz_model_shapes(npz_model):
    num_vertices = KEPT_VERTEX_COUNT + 2 * EYEBALL_VERTICES
    assert npz_model.v_template.shape == (num_vertices, 3)
    assert npz_model.faces.shape == (28068 + 2 * EYEBALL_FACES, 3) and npz_model.faces.dtype == np.int64
    assert npz_model.shapedirs.shape == (num_vertices, 3, 157)
    assert npz_model.num_shape == 100 and npz_model.num_expression == 57
    assert len(npz_model.expression_names) == 57 and "jawOpen" in npz_model.expression_names
    assert npz_model.posedirs.shape == (num_vertices, 3, 36) and not npz_model.posedirs.any()
    assert npz_model.j_regressor.shape == (len(JOINT_NAMES), num_vertices)
    assert npz_model.weights.shape == (num_vertices, len(JOINT_NAMES))
    np.testing.assert_array_equal(npz_model.kintree_parents, [-1, 0, 1, 1, 1])
    assert npz_model.landmark_faces.shape == (68,) and npz_model.landmark_bary.shape == (68, 3)
    assert npz_model.vertex_colors is None
    assert npz_model.vertex_regions.shape == (num_vertices,) and npz_model.vertex_regions.dtype == np.uint8


@needs_ict_data
def test_kit_layout_matches_npz(npz_model, kit_model):
    np.testing.assert_allclose(kit_model.v_template, npz_model.v_template, atol=1e-7)  # npz holds float32 cm
    np.testing.assert_array_equal(kit_model.faces, npz_model.faces)
    assert kit_model.num_shape == 2 and kit_model.expression_names == SAMPLE_EXPRESSIONS
    np.testing.assert_allclose(kit_model.shapedirs[:, :, :2], npz_model.shapedirs[:, :, :2], atol=1e-8)
    for index, name in enumerate(kit_model.expression_names):
        npz_column = npz_model.num_shape + npz_model.expression_index(name)
        np.testing.assert_allclose(
            kit_model.shapedirs[:, :, 2 + index], npz_model.shapedirs[:, :, npz_column], atol=1e-8
        )
    np.testing.assert_array_equal(kit_model.landmark_faces, npz_model.landmark_faces)
    np.testing.assert_array_equal(kit_model.landmark_bary, npz_model.landmark_bary)
    np.testing.assert_array_equal(kit_model.vertex_regions, npz_model.vertex_regions)
    assert (kit_model.j_regressor != npz_model.j_regressor).nnz == 0
    np.testing.assert_allclose(kit_model.weights, npz_model.weights, atol=1e-6)


@needs_ict_data
def test_kit_layout_in_a_facexmodel_subfolder(tmp_path, kit_model):
    kit_folder = tmp_path / "ICT-FaceKit" / "FaceXModel"
    kit_folder.mkdir(parents=True)
    for source in ICT_KIT_SAMPLE.iterdir():
        (kit_folder / source.name).symlink_to(source)
    nested = load_ict_model(kit_folder.parent)
    np.testing.assert_array_equal(nested.v_template, kit_model.v_template)
    assert nested.expression_names == kit_model.expression_names


@needs_ict_data
def test_metres_and_centring(npz_model):
    landmarks = npz_model.landmarks(npz_model.v_template)
    assert np.linalg.norm(landmarks[36] - landmarks[45]) == pytest.approx(0.089, abs=0.002)
    face_and_head = np.isin(npz_model.vertex_regions, (Region.FACE, Region.HEAD, Region.NECK))
    np.testing.assert_allclose(npz_model.v_template[face_and_head].mean(axis=0), 0.0, atol=1e-9)
    nose_tip = landmarks[30]
    assert 0.06 < nose_tip[2] < 0.09 and abs(nose_tip[0]) < 1e-6  # +z out of the face
    assert landmarks[45, 0] > 0 > landmarks[36, 0]  # +x towards the subject's left
    assert landmarks[19, 1] > landmarks[8, 1]  # +y up: brows above the chin


@needs_ict_data
def test_landmarks_sit_on_vertices(npz_model):
    assert set(np.unique(npz_model.landmark_bary)) == {0.0, 1.0}
    np.testing.assert_array_equal(npz_model.landmark_bary.sum(axis=1), 1.0)


@needs_ict_data
def test_joint_regressor_and_skinning_weights(npz_model):
    np.testing.assert_allclose(np.asarray(npz_model.j_regressor.sum(axis=1)).ravel(), 1.0)
    assert npz_model.j_regressor.min() >= 0
    joints = np.asarray(npz_model.j_regressor @ npz_model.v_template)
    global_joint, neck, jaw, left_eye, right_eye = joints
    assert global_joint[1] < neck[1] < jaw[1] < left_eye[1]
    np.testing.assert_allclose(left_eye * [-1, 1, 1], right_eye, atol=1e-6)
    assert left_eye[0] == pytest.approx(0.031, abs=0.004)
    np.testing.assert_allclose(joints[:3, 0], 0.0, atol=1e-6)

    weights = npz_model.weights
    np.testing.assert_allclose(weights.sum(axis=1), 1.0)
    assert weights.min() >= 0 and not weights[:KEPT_VERTEX_COUNT, 2:].any()  # the jaw and eyelids are blendshapes
    np.testing.assert_array_equal(weights[KEPT_VERTEX_COUNT:, 3:].sum(axis=1), 1.0)  # added eyeballs ride the eye joints
    above_neck = npz_model.v_template[:KEPT_VERTEX_COUNT, 1] > neck[1]
    np.testing.assert_array_equal(weights[:KEPT_VERTEX_COUNT][above_neck, 1], 1.0)
    lowest = np.argmin(npz_model.v_template[:, 1])
    assert weights[lowest, 0] == 1.0


@needs_ict_data
def test_regions(npz_model):
    regions = npz_model.vertex_regions
    counts = np.bincount(regions, minlength=5)
    assert counts[Region.MOUTH] == 2046 and counts[Region.EYE] == 768 + 2 * EYEBALL_VERTICES
    assert counts[Region.FACE] > 8000 and counts[Region.HEAD] > 1000 and counts[Region.NECK] > 0
    chin_height = npz_model.landmarks(npz_model.v_template)[8, 1]
    assert npz_model.v_template[regions == Region.NECK, 1].max() < chin_height
    landmark_vertices = npz_model.faces[npz_model.landmark_faces, npz_model.landmark_bary.argmax(axis=1)]
    assert (regions[landmark_vertices] == Region.FACE).all()


@needs_ict_data
def test_eyeballs_sit_in_their_sockets_for_any_identity(npz_model):
    rng = np.random.default_rng(3)
    vertices = npz_model.vertices(shape=rng.normal(size=npz_model.num_shape))
    joints = np.asarray(npz_model.j_regressor @ vertices)
    left_ball = vertices[KEPT_VERTEX_COUNT : KEPT_VERTEX_COUNT + EYEBALL_VERTICES]
    np.testing.assert_allclose(left_ball.mean(axis=0), joints[3], atol=1e-6)
    landmarks = npz_model.landmarks(vertices)
    corner_gap = np.linalg.norm(landmarks[[42, 45]] - joints[3], axis=1)
    assert (corner_gap > 0.008).all() and (corner_gap < 0.025).all()


@needs_ict_data
def test_neck_pose_turns_the_head_and_jaw_pose_does_nothing(npz_model):
    neck_turn = np.zeros(15)
    neck_turn[4] = 0.3
    turned = npz_model.vertices(pose=neck_turn)
    landmarks = npz_model.landmarks(turned)
    assert np.linalg.norm(landmarks[30] - npz_model.landmarks(npz_model.v_template)[30]) > 0.01
    jaw_open = np.zeros(15)
    jaw_open[6] = 0.3
    np.testing.assert_allclose(npz_model.vertices(pose=jaw_open), npz_model.v_template, atol=1e-12)


@needs_ict_data
def test_save_and_load_round_trip(tmp_path, npz_model):
    npz_model.save(tmp_path / "ict_flame.pkl")
    loaded = load_model(tmp_path / "ict_flame.pkl")
    np.testing.assert_array_equal(loaded.v_template, npz_model.v_template)
    np.testing.assert_array_equal(loaded.faces, npz_model.faces)
    np.testing.assert_array_equal(loaded.shapedirs, npz_model.shapedirs)
    assert loaded.num_shape == npz_model.num_shape and loaded.expression_names == npz_model.expression_names
    np.testing.assert_array_equal(loaded.weights, npz_model.weights)
    np.testing.assert_array_equal(loaded.j_regressor.toarray(), npz_model.j_regressor.toarray())
    np.testing.assert_array_equal(loaded.kintree_parents, npz_model.kintree_parents)
    np.testing.assert_array_equal(loaded.landmark_faces, npz_model.landmark_faces)
    np.testing.assert_array_equal(loaded.landmark_bary, npz_model.landmark_bary)
    np.testing.assert_array_equal(loaded.vertex_regions, npz_model.vertex_regions)
    assert loaded.vertex_colors is None
    pose = np.zeros(15)
    pose[3:6] = [0.2, -0.1, 0.05]
    np.testing.assert_allclose(loaded.vertices(pose=pose), npz_model.vertices(pose=pose))


def test_missing_path_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.npz"):
        load_ict_model(tmp_path / "nowhere.npz")


def test_npz_without_a_required_array_names_the_key(tmp_path):
    path = tmp_path / "partial.npz"
    np.savez(path, neutral=np.zeros((4, 3)), triangles=np.zeros((1, 3), dtype=np.int32))
    with pytest.raises(ValueError, match=r"partial\.npz.*'identity_deltas'"):
        load_ict_model(path)


def test_npz_with_a_misshapen_array_names_it(tmp_path):
    path = tmp_path / "misshapen.npz"
    np.savez(
        path, neutral=np.zeros((4, 3)), triangles=np.array([[0, 1, 2]]), identity_deltas=np.zeros((2, 4, 3)),
        expression_deltas=np.zeros((1, 5, 3)), expression_names=np.array(["jawOpen"]),
        landmarks68=np.zeros(68, dtype=np.int64), region=np.zeros(4, dtype=np.uint8),
    )
    with pytest.raises(ValueError, match=r"misshapen\.npz.*'expression_deltas'"):
        load_ict_model(path)


def test_folder_without_the_neutral_mesh_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="generic_neutral_mesh.obj"):
        load_ict_model(tmp_path)


def test_folder_without_vertex_indices_json_is_file_not_found(tmp_path):
    (tmp_path / "generic_neutral_mesh.obj").write_text("v 0 0 0\n")
    with pytest.raises(FileNotFoundError, match="vertex_indices.json"):
        load_ict_model(tmp_path)


def test_vertex_indices_json_without_landmarks_names_the_key(tmp_path):
    (tmp_path / "generic_neutral_mesh.obj").write_text("v 0 0 0\n")
    (tmp_path / "vertex_indices.json").write_text(json.dumps({"expressions": []}))
    with pytest.raises(ValueError, match="idx_to_landmark_verts"):
        load_ict_model(tmp_path)
