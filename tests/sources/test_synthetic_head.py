"""The procedural synthetic head model: structure, rig, symmetry, proportions, detectability."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import scipy.sparse
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from nphm_core.frontend.landmarks.ibug import MEDIAPIPE_TO_IBUG68 as _MEDIAPIPE_TO_IBUG68
from nphm_core.scans.morphable import LANDMARKS_USED, Region, load_model
from nphm_core.sources.synthetic_head import build_synthetic_head_model

_HAS_MEDIAPIPE = importlib.util.find_spec("mediapipe") is not None
_HAS_OPEN3D = importlib.util.find_spec("open3d") is not None
requires_mediapipe = pytest.mark.skipif(
    not (_HAS_MEDIAPIPE and _HAS_OPEN3D),
    reason="mediapipe (face mesh) and open3d (ray casting) are needed to render and detect the head",
)


_REQUIRED_EXPRESSIONS = (
    "browDown_L", "browDown_R", "browInnerUp", "browOuterUp_L", "browOuterUp_R", "cheekPuff",
    "eyeBlink_L", "eyeBlink_R", "jawForward", "mouthSmile_L", "mouthSmile_R", "mouthFrown_L",
    "mouthFrown_R", "mouthPucker", "mouthFunnel", "mouthLeft", "mouthRight", "mouthDimple_L",
    "mouthDimple_R", "mouthStretch_L", "mouthStretch_R", "mouthRollLower", "mouthRollUpper",
    "mouthShrugLower", "mouthPress_L", "mouthPress_R", "noseSneer_L", "noseSneer_R",
)


@pytest.fixture(scope="module")
def model(synthetic_head):
    return synthetic_head


def _jaw_pose(angle: float) -> np.ndarray:
    pose = np.zeros(15)
    pose[6] = angle
    return pose


def test_the_build_is_deterministic():
    """Two builds under the same thread count (the stages pin it: base.threads) are equal
    to the bit; BLAS sums in another order with another count."""
    with threadpool_limits(1):
        model, again = build_synthetic_head_model(seed=0), build_synthetic_head_model(seed=0)
    for name in ("v_template", "faces", "shapedirs", "posedirs", "weights", "landmark_faces",
                 "landmark_bary", "vertex_colors", "vertex_regions", "kintree_parents"):
        assert np.array_equal(getattr(model, name), getattr(again, name)), name
    assert (model.j_regressor != again.j_regressor).nnz == 0
    assert model.expression_names == again.expression_names


def test_array_shapes_and_dtypes(model):
    v = model.num_vertices
    assert 8000 <= v <= 15000
    assert model.v_template.shape == (v, 3) and model.v_template.dtype == np.float64
    assert model.faces.ndim == 2 and model.faces.shape[1] == 3 and model.faces.dtype == np.int64
    assert model.faces.min() == 0 and model.faces.max() == v - 1
    assert model.num_shape == 100
    assert model.shapedirs.shape == (v, 3, 100 + len(model.expression_names))
    assert model.shapedirs.dtype == np.float64
    assert model.posedirs.shape == (v, 3, 36) and model.posedirs.dtype == np.float64
    assert isinstance(model.j_regressor, scipy.sparse.csr_matrix) and model.j_regressor.shape == (5, v)
    assert model.weights.shape == (v, 5) and model.weights.dtype == np.float64
    assert model.kintree_parents.tolist() == [-1, 0, 1, 1, 1]
    assert model.landmark_faces.shape == (68,) and model.landmark_faces.dtype == np.int64
    assert model.landmark_bary.shape == (68, 3) and model.landmark_bary.dtype == np.float64
    assert model.vertex_colors.shape == (v, 3) and model.vertex_colors.dtype == np.uint8
    assert model.vertex_regions.shape == (v,) and model.vertex_regions.dtype == np.uint8
    assert set(_REQUIRED_EXPRESSIONS) <= set(model.expression_names)
    np.testing.assert_allclose(model.landmark_bary.sum(axis=1), 1.0, atol=1e-6)
    assert np.all(model.landmark_bary >= -1e-6)


def test_template_is_centred(model):
    assert np.all(np.abs(model.v_template.mean(axis=0)) < 0.003)


def test_skinning_weights_are_a_partition_of_unity(model):
    assert np.all(model.weights >= 0.0)
    np.testing.assert_allclose(model.weights.sum(axis=1), 1.0, atol=1e-12)
    eyes = model.vertex_regions == Region.EYE
    assert np.all(model.weights[eyes][:, 3:].sum(axis=1) == 1.0)
    lower_lip = model.landmarks(model.v_template)[57]
    nearest = np.argmin(np.linalg.norm(model.v_template - lower_lip, axis=1))
    assert model.weights[nearest, 2] > 0.95


def test_joint_regressor_rows_sum_to_one_and_find_the_joints(model):
    np.testing.assert_allclose(np.asarray(model.j_regressor.sum(axis=1)).ravel(), 1.0, atol=1e-9)
    joints = model.j_regressor @ model.v_template
    eyes = model.v_template[model.vertex_regions == Region.EYE]
    for joint, eye in ((joints[3], eyes[eyes[:, 0] > 0]), (joints[4], eyes[eyes[:, 0] < 0])):
        # The rotation centre: mid-box in x and y, a little behind mid-box in z (cornea).
        box_centre = 0.5 * (eye.min(axis=0) + eye.max(axis=0))
        np.testing.assert_allclose(joint[:2], box_centre[:2], atol=1e-4)
        assert -0.001 < joint[2] - box_centre[2] < 0.0
    assert np.all(np.abs(joints[:3, 0]) < 1e-3)
    root, neck, jaw = joints[:3]
    assert root[1] < neck[1] < jaw[1] < joints[3, 1]
    landmarks = model.landmarks(model.v_template)
    assert jaw[2] < landmarks[48, 2] - 0.05  # the jaw joint is well behind the mouth


def test_positive_jaw_rotation_opens_the_mouth(model):
    gaps, lower_lip_heights, upper_lip_heights = [], [], []
    for angle in (0.0, 0.1, 0.2, 0.3):
        landmarks = model.landmarks(model.vertices(pose=_jaw_pose(angle)))
        gaps.append(np.linalg.norm(landmarks[[61, 62, 63]] - landmarks[[67, 66, 65]], axis=1).mean())
        lower_lip_heights.append(landmarks[57, 1])
        upper_lip_heights.append(landmarks[51, 1])
    assert np.all(np.diff(gaps) > 0.005)
    assert gaps[-1] > 0.025
    assert np.all(np.diff(lower_lip_heights) < 0)
    assert np.ptp(upper_lip_heights) < 0.002


def test_template_is_mirror_symmetric(model):
    head = model.v_template[model.vertex_regions != Region.EYE]
    distance, _ = cKDTree(head).query(head * np.array([-1.0, 1.0, 1.0]))
    assert np.median(distance) < 0.0015
    assert np.percentile(distance, 95) < 0.004


def test_proportions_match_flame(model):
    landmarks = model.landmarks(model.v_template)
    outer_eyes = np.linalg.norm(landmarks[36] - landmarks[45])
    inner_eyes = np.linalg.norm(landmarks[39] - landmarks[42])
    mouth = np.linalg.norm(landmarks[48] - landmarks[54])
    jaw = np.linalg.norm(landmarks[0] - landmarks[16])
    assert outer_eyes == pytest.approx(0.0915, rel=0.1)
    assert inner_eyes == pytest.approx(0.036, rel=0.1)
    assert mouth == pytest.approx(0.048, rel=0.1)
    assert jaw == pytest.approx(0.152, rel=0.1)
    assert landmarks[30, 2] == pytest.approx(0.076, abs=0.01)
    # Subject's right (iBUG 36, 0) is at -x.
    assert landmarks[36, 0] < 0 < landmarks[45, 0] and landmarks[0, 0] < 0 < landmarks[16, 0]


def test_regions_cover_the_parts(model):
    counts = np.bincount(model.vertex_regions, minlength=5)
    assert np.all(counts[[Region.FACE, Region.HEAD, Region.MOUTH, Region.EYE, Region.NECK]] > 100)
    landmarks = model.landmarks(model.v_template)
    nearest = cKDTree(model.v_template).query(landmarks[[30, 8]])[1]
    assert np.all(model.vertex_regions[nearest] == Region.FACE)
    mouth = model.v_template[model.vertex_regions == Region.MOUTH]
    assert np.all(mouth[:, 2] < landmarks[62, 2])  # behind the lips
    assert np.all(np.abs(mouth[:, 0]) < 0.03)


def test_identity_components_are_orthogonal_with_decreasing_variance(model):
    basis = model.shapedirs[:, :, : model.num_shape].reshape(-1, model.num_shape)
    gram = basis.T @ basis
    norms = np.sqrt(np.diag(gram))
    np.testing.assert_allclose(gram / np.outer(norms, norms), np.eye(model.num_shape), atol=1e-8)
    assert np.all(np.diff(norms) <= 1e-12)
    rng = np.random.default_rng(0)
    widths = [np.ptp(model.vertices(shape=rng.normal(size=model.num_shape))[:, 0]) for _ in range(60)]
    spread = np.std(widths) / np.mean(widths)
    assert 0.02 < spread < 0.06


def test_left_expressions_act_on_the_subjects_left(model):
    for name in ("mouthSmile_L", "browDown_L", "eyeBlink_L", "noseSneer_L"):
        displacement = np.linalg.norm(model.shapedirs[:, :, model.num_shape + model.expression_index(name)], axis=1)
        left = displacement[model.v_template[:, 0] > 0.005].sum()
        right = displacement[model.v_template[:, 0] < -0.005].sum()
        assert left > 5.0 * right, name
    smile = model.shapedirs[:, :, model.num_shape + model.expression_index("mouthSmile_L")]
    assert 0.004 < np.linalg.norm(smile, axis=1).max() < 0.012


def test_posedirs_hold_only_the_jaw_corrective(model):
    used = np.flatnonzero(np.abs(model.posedirs).sum(axis=(0, 1)) > 0)
    assert used.tolist() == [14, 16]


def test_save_and_load_round_trip(model, tmp_path):
    path = tmp_path / "synthetic_head.pkl"
    model.save(path)
    loaded = load_model(path)
    np.testing.assert_array_equal(loaded.v_template, model.v_template)
    np.testing.assert_array_equal(loaded.landmark_faces, model.landmark_faces)
    np.testing.assert_array_equal(loaded.vertex_regions, model.vertex_regions)
    np.testing.assert_allclose(loaded.vertices(pose=_jaw_pose(0.2)), model.vertices(pose=_jaw_pose(0.2)))


# ---------------------------------------------------------------------------------------
# Rendering and MediaPipe (test-only helpers; the project's renderer lives elsewhere).
# ---------------------------------------------------------------------------------------

_IMAGE_SIZE = 512
_FOCAL_PX = 1100.0
_CAMERA_Z = 0.6


def _camera_rays(pixels: np.ndarray) -> np.ndarray:
    """(N, 6) float32 rays from a pinhole at (0, 0, 0.6) m looking down -z, y up."""
    directions = np.stack([
        (pixels[:, 0] - _IMAGE_SIZE / 2) / _FOCAL_PX,
        -(pixels[:, 1] - _IMAGE_SIZE / 2) / _FOCAL_PX,
        -np.ones(len(pixels)),
    ], axis=1)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    origins = np.broadcast_to([0.0, 0.0, _CAMERA_Z], directions.shape)
    return np.concatenate([origins, directions], axis=1).astype(np.float32)


def _render(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray):
    """Albedo times Lambert shading (ambient 0.5, light at the camera) on mid grey.

    Returns the (512, 512, 3) uint8 RGB image and the ray-casting scene.
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    u, v = np.meshgrid(np.arange(_IMAGE_SIZE) + 0.5, np.arange(_IMAGE_SIZE) + 0.5)
    rays = _camera_rays(np.stack([u.ravel(), v.ravel()], axis=1))
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    hit = np.isfinite(hits["t_hit"].numpy())
    face_ids = hits["primitive_ids"].numpy()[hit].astype(np.int64)
    uv = hits["primitive_uvs"].numpy()[hit]
    bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    albedo = np.einsum("nk,nkc->nc", bary, colours[faces[face_ids]].astype(np.float64))
    corners = vertices[faces[face_ids]]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    lambert = np.abs(np.einsum("nc,nc->n", normals, rays[hit, 3:]))
    image = np.full((_IMAGE_SIZE * _IMAGE_SIZE, 3), 128.0)
    image[hit] = albedo * (0.5 + 0.5 * lambert)[:, None]
    return np.clip(np.rint(image), 0, 255).astype(np.uint8).reshape(_IMAGE_SIZE, _IMAGE_SIZE, 3), scene


def _mediapipe_ibug68(image: np.ndarray) -> np.ndarray | None:
    """(68, 2) pixel positions of MediaPipe's face mesh mapped to iBUG-68, or None."""
    import mediapipe as mp

    with mp.solutions.face_mesh.FaceMesh(
        static_image_mode=True, max_num_faces=1, refine_landmarks=True, min_detection_confidence=0.5,
    ) as face_mesh:
        result = face_mesh.process(image)
    if not result.multi_face_landmarks:
        return None
    points = np.array([[p.x, p.y] for p in result.multi_face_landmarks[0].landmark]) * _IMAGE_SIZE
    return np.array([points[list(ids)].mean(axis=0) for ids in _MEDIAPIPE_TO_IBUG68])


@requires_mediapipe
def test_mediapipe_finds_the_mean_head_and_agrees_with_its_landmarks(model):
    import open3d as o3d

    vertices = model.vertices(pose=_jaw_pose(0.05))
    image, scene = _render(vertices, model.faces, model.vertex_colors)
    detected = _mediapipe_ibug68(image)
    assert detected is not None, "MediaPipe face mesh found no face in the frontal render"
    rays = _camera_rays(detected[LANDMARKS_USED])
    depth = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    hit = np.isfinite(depth)
    assert hit.mean() > 0.9
    back_projected = rays[hit, :3] + rays[hit, 3:] * depth[hit, None]
    errors = np.linalg.norm(back_projected - model.landmarks(vertices)[LANDMARKS_USED][hit], axis=1)
    assert np.median(errors) < 0.003
