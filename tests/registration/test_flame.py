"""FLAME-format models: LBS against a naive per-vertex reference, torch against numpy, and
the chumpy-free pickle reader."""
from __future__ import annotations

import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse
import torch
from scipy.spatial.transform import Rotation

from nphm_core.registration.flame_layer import FlameLayer, batch_rodrigues
from nphm_core.scans.morphable import MorphableModel, linear_blend_skinning, load_model

NUM_VERTICES, NUM_JOINTS, NUM_SHAPE, NUM_EXPRESSION = 40, 5, 6, 4
PARENTS = np.array([-1, 0, 1, 1, 1])


def tiny_model(rng: np.random.Generator, num_shape: int = NUM_SHAPE, num_expression: int = NUM_EXPRESSION) -> MorphableModel:
    vertices = rng.normal(size=(NUM_VERTICES, 3)) * 0.05
    faces = np.array([[i, i + 1, i + 2] for i in range(NUM_VERTICES - 2)])
    weights = rng.dirichlet(np.ones(NUM_JOINTS) * 0.5, size=NUM_VERTICES)
    regressor = rng.dirichlet(np.ones(NUM_VERTICES), size=NUM_JOINTS)
    return MorphableModel(
        v_template=vertices,
        faces=faces,
        shapedirs=rng.normal(size=(NUM_VERTICES, 3, num_shape + num_expression)) * 0.01,
        num_shape=num_shape,
        posedirs=rng.normal(size=(NUM_VERTICES, 3, 9 * (NUM_JOINTS - 1))) * 0.01,
        j_regressor=scipy.sparse.csr_matrix(regressor),
        weights=weights,
        kintree_parents=PARENTS.copy(),
        landmark_faces=rng.integers(0, len(faces), 68),
        landmark_bary=rng.dirichlet(np.ones(3), size=68),
        expression_names=[f"e{i}" for i in range(num_expression)],
    )


def naive_lbs(model: MorphableModel, shape, expression, pose) -> np.ndarray:
    """Vertex by vertex, joint by joint, straight from the definition."""
    coefficients = np.concatenate([shape, expression])
    v_shaped = model.v_template + np.einsum("vck,k->vc", model.shapedirs, coefficients)
    joints = model.j_regressor.toarray() @ v_shaped
    rotations = [Rotation.from_rotvec(pose[3 * j : 3 * j + 3]).as_matrix() for j in range(NUM_JOINTS)]
    feature = np.concatenate([(rotations[j] - np.eye(3)).ravel() for j in range(1, NUM_JOINTS)])
    world = []
    for j in range(NUM_JOINTS):
        local = np.eye(4)
        local[:3, :3] = rotations[j]
        local[:3, 3] = joints[j] - (joints[PARENTS[j]] if PARENTS[j] >= 0 else 0)
        world.append(local if PARENTS[j] < 0 else world[PARENTS[j]] @ local)
    out = np.zeros_like(v_shaped)
    for v in range(NUM_VERTICES):
        rest = v_shaped[v] + model.posedirs[v] @ feature
        for j in range(NUM_JOINTS):
            moved = world[j][:3, :3] @ (rest - joints[j]) + world[j][:3, 3]
            out[v] += model.weights[v, j] * moved
    return out


@pytest.mark.parametrize("trial", range(5))
def test_numpy_and_torch_lbs_match_the_naive_reference(trial):
    rng = np.random.default_rng(trial)
    model = tiny_model(rng)
    shape, expression = rng.normal(size=NUM_SHAPE), rng.uniform(size=NUM_EXPRESSION)
    pose = rng.uniform(-1.0, 1.0, size=3 * NUM_JOINTS)
    reference = naive_lbs(model, shape, expression, pose)
    np.testing.assert_allclose(model.vertices(shape, expression, pose), reference, atol=1e-12)

    layer = FlameLayer(model, dtype=torch.float64)
    batch = torch.as_tensor(np.stack([shape, shape * 0.5]))
    got = layer(batch, torch.as_tensor(np.stack([expression, expression])), torch.as_tensor(np.stack([pose, pose * 0.0])))
    np.testing.assert_allclose(got[0].numpy(), reference, atol=1e-10)
    rest = model.shaped_vertices(shape * 0.5, expression)
    np.testing.assert_allclose(got[1].numpy(), rest, atol=1e-10)  # zero pose = blendshapes only
    landmarks = layer.landmarks(got)[0].numpy()
    np.testing.assert_allclose(landmarks, model.landmarks(reference), atol=1e-10)


def test_numpy_lbs_function_on_its_own(rng):
    model = tiny_model(rng)
    pose = rng.uniform(-0.5, 0.5, size=(NUM_JOINTS, 3))
    v_shaped = model.shaped_vertices()
    got = linear_blend_skinning(v_shaped, pose, model.posedirs, model.j_regressor, model.weights, model.kintree_parents)
    np.testing.assert_allclose(got, naive_lbs(model, np.zeros(NUM_SHAPE), np.zeros(NUM_EXPRESSION), pose.ravel()), atol=1e-12)


def test_rodrigues_matches_scipy_and_is_smooth_at_zero(rng):
    vectors = rng.normal(size=(50, 3))
    np.testing.assert_allclose(batch_rodrigues(torch.as_tensor(vectors)).numpy(), Rotation.from_rotvec(vectors).as_matrix(), atol=1e-7)
    zero = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    batch_rodrigues(zero).sum().backward()
    assert torch.isfinite(zero.grad).all()


def test_layer_gradients_match_finite_differences(rng):
    layer = FlameLayer(tiny_model(rng), dtype=torch.float64)
    inputs = (
        torch.tensor(rng.normal(size=(1, NUM_SHAPE)), requires_grad=True),
        torch.tensor(rng.uniform(size=(1, NUM_EXPRESSION)), requires_grad=True),
        torch.tensor(rng.uniform(-0.5, 0.5, size=(1, 3 * NUM_JOINTS)), requires_grad=True),
    )
    assert torch.autograd.gradcheck(lambda s, e, p: layer.landmarks(layer(s, e, p)), inputs, eps=1e-6, atol=1e-5)


def test_restricted_layer_moves_its_vertices_exactly_like_the_full_one(rng):
    model = tiny_model(rng)
    model.landmark_faces = rng.integers(0, 5, 68)  # landmarks on the first few faces only
    full = FlameLayer(model, dtype=torch.float64)
    part = FlameLayer(model, vertex_ids=np.array([3, 17, 30]), dtype=torch.float64)
    assert set([3, 17, 30]) <= set(part.vertex_ids.tolist()) and len(part.vertex_ids) < NUM_VERTICES
    args = (
        torch.as_tensor(rng.normal(size=(2, NUM_SHAPE))),
        torch.as_tensor(rng.uniform(size=(2, NUM_EXPRESSION))),
        torch.as_tensor(rng.uniform(-0.7, 0.7, size=(2, 15))),
    )
    every, some = full(*args), part(*args)
    np.testing.assert_allclose(some.numpy(), every[:, part.vertex_ids].numpy(), atol=1e-12)
    np.testing.assert_allclose(part.landmarks(some).numpy(), full.landmarks(every).numpy(), atol=1e-12)


def test_truncated_layer_uses_the_leading_components(rng):
    model = tiny_model(rng)
    layer = FlameLayer(model, num_shape=3, num_expression=2, dtype=torch.float64)
    shape, expression = rng.normal(size=3), rng.uniform(size=2)
    got = layer(torch.as_tensor(shape[None]), torch.as_tensor(expression[None]), torch.zeros(1, 15, dtype=torch.float64))
    np.testing.assert_allclose(got[0].numpy(), model.shaped_vertices(shape, expression), atol=1e-12)
    with pytest.raises(ValueError, match="asked for 7"):
        FlameLayer(model, num_shape=7)


def _flame_2020_like_dict(model: MorphableModel, shapedirs) -> dict:
    """What FLAME 2020's generic_model.pkl holds (no landmark embedding, no component count)."""
    return model.flame_arrays(shapedirs)


@pytest.fixture
def chumpy_pickle(tmp_path, rng, monkeypatch):
    """A pickle written with chumpy-like objects (a stand-in module named chumpy.ch), which
    is then removed so that reading must not need it."""
    model = tiny_model(rng, num_shape=8, num_expression=100)  # FLAME files end in 100 expressions
    module = types.ModuleType("chumpy.ch")

    class Ch:
        pass

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    module.Ch = Ch
    monkeypatch.setitem(sys.modules, "chumpy", types.ModuleType("chumpy"))
    monkeypatch.setitem(sys.modules, "chumpy.ch", module)
    path = tmp_path / "generic_model.pkl"
    shapedirs = Ch()
    shapedirs.x = model.shapedirs  # chumpy keeps its value in the pickled state under 'x'
    with open(path, "wb") as handle:
        pickle.dump(_flame_2020_like_dict(model, shapedirs), handle, protocol=2)
    monkeypatch.delitem(sys.modules, "chumpy")
    monkeypatch.delitem(sys.modules, "chumpy.ch")
    embedding = tmp_path / "landmark_embedding.npy"
    np.save(embedding, {"full_lmk_faces_idx": model.landmark_faces[None], "full_lmk_bary_coords": model.landmark_bary[None]}, allow_pickle=True)
    return model, path, embedding


def test_chumpy_free_loader_reads_a_flame_2020_style_pickle(chumpy_pickle):
    model, path, embedding = chumpy_pickle
    assert "chumpy" not in sys.modules
    loaded = load_model(path, landmark_embedding=embedding)
    np.testing.assert_array_equal(loaded.shapedirs, model.shapedirs)
    assert loaded.num_shape == 8 and loaded.num_expression == 100
    np.testing.assert_array_equal(loaded.kintree_parents, PARENTS)
    np.testing.assert_allclose(loaded.landmarks(loaded.v_template), model.landmarks(model.v_template))
    assert "chumpy" not in sys.modules


def test_round_trip_of_the_projects_own_format(tmp_path, rng):
    model = tiny_model(rng)
    model.save(tmp_path / "model.pkl")
    loaded = load_model(tmp_path / "model.pkl")
    assert loaded.num_shape == NUM_SHAPE and loaded.expression_names == model.expression_names
    np.testing.assert_allclose(loaded.vertices(pose=np.full(15, 0.2)), model.vertices(pose=np.full(15, 0.2)))


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d.pop("posedirs"), "FLAME pickle has no key 'posedirs'"),
        (lambda d: d.update(posedirs=np.zeros((NUM_VERTICES, 3, 35))), "key 'posedirs' has shape (40, 3, 35), expected (40, 3, 36)"),
        (lambda d: d.update(weights=np.zeros((NUM_VERTICES, 4))), "key 'weights' has shape (40, 4), expected (40, 5)"),
        (lambda d: d.update(v_template=np.zeros((NUM_VERTICES, 2))), "key 'v_template' has shape (40, 2), expected (V, 3)"),
    ],
)
def test_bad_pickles_name_the_key(tmp_path, rng, change, message):
    model = tiny_model(rng)
    data = _flame_2020_like_dict(model, model.shapedirs)
    change(data)
    path = tmp_path / "bad.pkl"
    with open(path, "wb") as handle:
        pickle.dump(data, handle)
    with pytest.raises(ValueError) as error:
        load_model(path)
    assert str(path) in str(error.value) and message in str(error.value)


def test_too_few_components_for_a_flame_file(tmp_path, rng):
    model = tiny_model(rng)
    path = tmp_path / "small.pkl"
    with open(path, "wb") as handle:
        pickle.dump(_flame_2020_like_dict(model, model.shapedirs), handle)
    with pytest.raises(ValueError, match="10 shapedirs components"):
        load_model(path)


def test_garbage_file_is_a_one_line_error(tmp_path):
    path = tmp_path / "model.pkl"
    path.write_bytes(b"not a pickle at all")
    with pytest.raises(ValueError, match="cannot read FLAME pickle"):
        load_model(path)
