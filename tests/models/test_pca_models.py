"""Global and Local PCA baselines on synthetic registrations made here (a few hundred vertices)."""
from __future__ import annotations

import logging
import math
import types

import numpy as np
import pytest
import trimesh
from toy_training import sphere_project

from nphm_core.models import train_pca
from nphm_core.models.config import IdentityModelParams, TrainPcaParams
from nphm_core.models.pca_models import (
    HeadPCA,
    LinearShapeModel,
    blend_weights,
    expression_deltas,
    fit_local_pca,
    fit_pca,
)
from nphm_core.models.train_pca import fit_baselines

REGION_MODES = 3
"""Independent deformation modes per anchor region in the synthetic data."""


def low_rank_samples(rng: np.random.Generator, count: int, vertices: int, rank: int, noise: float = 0.0) -> np.ndarray:
    """(count, vertices, 3) = mean + rank random directions with N(0, 1) weights (+ noise)."""
    mean = rng.normal(size=(vertices, 3))
    directions = rng.normal(size=(rank, vertices, 3)) * np.linspace(1.0, 0.2, rank)[:, None, None]
    weights = rng.normal(size=(count, rank))
    return mean + np.einsum("sr,rvd->svd", weights, directions) + noise * rng.normal(size=(count, vertices, 3))


def sphere_template() -> np.ndarray:
    """(642, 3) icosphere of radius 0.6 NPHM units, head-sized."""
    return np.asarray(trimesh.creation.icosphere(subdivisions=3, radius=0.6).vertices)


def farthest_vertices(points: np.ndarray, count: int) -> np.ndarray:
    """Ids of ``count`` well-spread points (farthest-point sampling from point 0)."""
    ids = [0]
    distance = np.linalg.norm(points - points[0], axis=1)
    for _ in range(count - 1):
        ids.append(int(distance.argmax()))
        distance = np.minimum(distance, np.linalg.norm(points - points[ids[-1]], axis=1))
    return np.array(ids)


def regional_fields(rng: np.random.Generator, template: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """(K * REGION_MODES, V, 3) deformation fields, each confined to a bump around one anchor."""
    fields = []
    for anchor in anchors:
        offset = template - anchor
        bump = np.exp(-np.sum(offset**2, axis=1) / 0.01)[:, None]
        for _ in range(REGION_MODES):
            linear, constant = rng.normal(size=(3, 3)), rng.normal(size=3)
            fields.append(0.05 * bump * (constant + 5.0 * offset @ linear.T))
    return np.array(fields)


def regional_samples(rng: np.random.Generator, template: np.ndarray, fields: np.ndarray, count: int) -> np.ndarray:
    """Template + every field with its own independent N(0, 1) weight, + 1e-4 noise."""
    weights = rng.normal(size=(count, fields.shape[0]))
    noise = 1e-4 * rng.normal(size=(count,) + template.shape)
    return template + np.einsum("sm,mvd->svd", weights, fields) + noise


def rms_error(reconstructed: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((reconstructed - truth) ** 2, axis=-1))))


def test_fit_pca_recovers_rank_r_data_exactly(rng):
    samples = low_rank_samples(rng, count=20, vertices=200, rank=4)
    model = fit_pca(samples, components=4)
    assert model.mean.dtype == np.float32 and model.basis.dtype == np.float32
    assert model.basis.shape == (4, 200, 3)
    reconstructed = model.reconstruct(model.project(samples))
    assert reconstructed.shape == samples.shape
    assert np.abs(reconstructed - samples).max() < 1e-5


def test_fit_pca_truncation_matches_covariance_eigendecomposition(rng):
    """A brute-force reference: eigenvectors of the (3V, 3V) sample covariance."""
    samples = rng.normal(size=(9, 5, 3))
    flat = samples.reshape(9, -1)
    centred = flat - flat.mean(axis=0)
    eigenvalues, eigenvectors = np.linalg.eigh(centred.T @ centred / (9 - 1))
    eigenvalues, eigenvectors = eigenvalues[::-1], eigenvectors[:, ::-1]
    for components in (1, 2, 3, 5):
        model = fit_pca(samples, components)
        top = eigenvectors[:, :components]
        reference_residual = np.sum((centred - centred @ top @ top.T) ** 2)
        residual = np.sum((model.reconstruct(model.project(samples)) - samples) ** 2)
        assert residual == pytest.approx(reference_residual, rel=1e-5)
        # Same subspace, and each component's squared length is its variance.
        flat_basis = model.basis.reshape(components, -1).astype(np.float64)
        directions = flat_basis / np.linalg.norm(flat_basis, axis=1, keepdims=True)
        np.testing.assert_allclose(directions.T @ directions, top @ top.T, atol=1e-5)
        np.testing.assert_allclose(np.sum(flat_basis**2, axis=1), eigenvalues[:components], rtol=1e-5)


def test_fit_pca_training_coefficients_have_unit_variance(rng):
    samples = low_rank_samples(rng, count=40, vertices=150, rank=6, noise=0.01)
    model = fit_pca(samples, components=6)
    coefficients = model.project(samples)
    np.testing.assert_allclose(coefficients.mean(axis=0), 0.0, atol=1e-4)
    np.testing.assert_allclose(np.cov(coefficients, rowvar=False), np.eye(6), atol=1e-4)


def test_fit_pca_caps_components_at_samples_minus_one(rng, caplog):
    samples = low_rank_samples(rng, count=6, vertices=50, rank=10)
    with caplog.at_level(logging.INFO, logger="nphm_core.models.pca_models"):
        model = fit_pca(samples, components=12)
    assert model.components == 5
    assert "capped at 5" in caplog.text
    assert np.abs(model.reconstruct(model.project(samples)) - samples).max() < 1e-5


def test_blend_weights_sum_to_one_and_global_member_takes_over_far_away(rng):
    anchors = rng.uniform(-0.3, 0.3, size=(6, 3))
    far = anchors.mean(axis=0) + np.array([3.0, 0.0, 0.0])
    points = np.concatenate([anchors, far[None], rng.uniform(-0.5, 0.5, size=(50, 3))])
    weights = blend_weights(points, anchors, blend_scale=0.01, global_distance_sq=0.2)
    assert weights.shape == (57, 7)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(weights[:6, -1] < 1e-6)  # at an anchor: exp(-20) relative to that anchor
    assert weights[6, -1] > 1.0 - 1e-9


def test_blend_weights_match_naive_loop(rng):
    anchors = rng.uniform(-0.4, 0.4, size=(5, 3))
    points = rng.uniform(-0.6, 0.6, size=(30, 3))
    blend_scale, global_distance_sq = 0.05, 0.2
    naive = np.zeros((30, 6))
    for v, point in enumerate(points):
        unnormalised = [math.exp(-float(np.sum((point - anchor) ** 2)) / blend_scale) for anchor in anchors]
        unnormalised.append(math.exp(-global_distance_sq / blend_scale))
        naive[v] = np.array(unnormalised) / sum(unnormalised)
    weights = blend_weights(points, anchors, blend_scale, global_distance_sq)
    np.testing.assert_allclose(weights, naive, rtol=1e-10, atol=1e-15)


def test_blend_weights_stable_where_every_exponential_underflows(rng):
    anchors = rng.uniform(-0.3, 0.3, size=(4, 3))
    points = np.array([[5.0, 5.0, 5.0], anchors[0] + 0.5])
    weights = blend_weights(points, anchors, blend_scale=1e-4, global_distance_sq=50.0)  # exp(-5e5): 0 in float64
    assert np.isfinite(weights).all()
    np.testing.assert_allclose(weights.sum(axis=1), 1.0)


def test_local_pca_equals_explicit_blend_of_regional_pcas(rng):
    template = sphere_template()
    anchors = template[farthest_vertices(template, 6)]
    samples = regional_samples(rng, template, regional_fields(rng, template, anchors), count=12)
    model = fit_local_pca(samples, anchors, template, components_per_region=3, coverage=1e-3, global_components=2)
    assert model.components == 6 * 3 + 2

    # Reference: each member's own PCA of its covered vertices, reconstructed on its own and
    # blended per vertex with the weights renormalised over the covering members.
    weights = blend_weights(template, anchors, 0.01, 0.2)
    covered = weights >= 1e-3
    covered[:, -1] = True
    member_counts = [3] * 6 + [2]
    coefficients = rng.normal(size=(4, model.components))
    blended = np.zeros((4,) + template.shape)
    total_weight = np.zeros(template.shape[0])
    start = 0
    for member, count in enumerate(member_counts):
        vertex_ids = np.flatnonzero(covered[:, member])
        regional = fit_pca(samples[:, vertex_ids], count)
        regional_vertices = regional.reconstruct(coefficients[:, start:start + count])
        blended[:, vertex_ids] += weights[vertex_ids, member, None] * regional_vertices
        total_weight[vertex_ids] += weights[vertex_ids, member]
        start += count
    blended /= total_weight[:, None]

    np.testing.assert_allclose(model.reconstruct(coefficients), blended, atol=1e-5)
    np.testing.assert_allclose(model.mean, samples.mean(axis=0), atol=1e-5)


def test_local_pca_generalises_better_than_global_pca_on_independent_regions(rng):
    """8 regions x 3 independent modes = 24 modes, 16 training samples.

    Global PCA can hold at most 15 of them (S - 1), whatever it asks for; Local PCA with
    the same total (8 x 3 + 3 global = 27) holds each region's 3 modes, so held-out
    subjects with unseen combinations of regional shapes reconstruct far better.
    """
    template = sphere_template()
    anchors = template[farthest_vertices(template, 8)]
    fields = regional_fields(rng, template, anchors)
    training, held_out = regional_samples(rng, template, fields, 16), regional_samples(rng, template, fields, 40)
    local = fit_local_pca(training, anchors, template, components_per_region=REGION_MODES, global_components=3)
    global_ = fit_pca(training, local.components)
    local_error = rms_error(local.reconstruct(local.project(held_out)), held_out)
    global_error = rms_error(global_.reconstruct(global_.project(held_out)), held_out)
    spread = rms_error(held_out, held_out.mean(axis=0))
    # Measured: local ~2e-4 (the noise), global ~1.2e-2, spread ~2.7e-2 NPHM units.
    assert local.components == 27 and global_.components == 15
    assert local_error < 1e-3
    assert local_error < 0.1 * global_error
    assert global_error < spread


def test_project_regularisation_is_ridge_and_shrinks_coefficients(rng):
    samples = low_rank_samples(rng, count=15, vertices=80, rank=5, noise=0.05)
    model = fit_pca(samples, components=5)
    targets = low_rank_samples(rng, count=3, vertices=80, rank=5)
    flat_basis = model.basis.reshape(5, -1).astype(np.float64)
    residual = (targets - model.mean).reshape(3, -1)
    norms = []
    for regularisation in (0.0, 1.0, 10.0, 100.0):
        coefficients = model.project(targets, regularisation=regularisation)
        reference = np.linalg.solve(flat_basis @ flat_basis.T + regularisation * np.eye(5), flat_basis @ residual.T).T
        np.testing.assert_allclose(coefficients, reference, rtol=1e-6, atol=1e-9)
        norms.append(np.linalg.norm(coefficients, axis=1))
    assert np.all(np.diff(np.array(norms), axis=0) < 0)
    # Vectorised batch = one at a time.
    np.testing.assert_allclose(model.project(targets[1], 1.0), model.project(targets, 1.0)[1], rtol=1e-12)


def test_project_ignores_redundant_components(rng):
    """A basis with a duplicated and a zero row still projects to the least-squares fit."""
    samples = low_rank_samples(rng, count=10, vertices=40, rank=3)
    pca = fit_pca(samples, 3)
    redundant = LinearShapeModel(pca.mean, np.concatenate([pca.basis, pca.basis[:1], np.zeros_like(pca.basis[:1])]))
    coefficients = redundant.project(samples)
    assert np.isfinite(coefficients).all()
    assert np.abs(coefficients[:, -1]).max() == 0.0
    assert np.abs(redundant.reconstruct(coefficients) - samples).max() < 1e-5


def test_linear_shape_model_save_load_round_trip(rng, tmp_path):
    model = fit_pca(low_rank_samples(rng, count=8, vertices=30, rank=4), 4)
    model.save(tmp_path / "identity.npz")
    loaded = LinearShapeModel.load(tmp_path / "identity.npz")
    np.testing.assert_array_equal(loaded.mean, model.mean)
    np.testing.assert_array_equal(loaded.basis, model.basis)


def test_head_pca_vertices_and_save_load(rng, tmp_path):
    neutral = low_rank_samples(rng, count=10, vertices=60, rank=4)
    subject_of_posed = np.repeat(np.arange(10), 3)
    posed = neutral[subject_of_posed] + low_rank_samples(rng, count=30, vertices=60, rank=3) * 0.1
    deltas = expression_deltas(neutral, posed, subject_of_posed)
    head = HeadPCA(identity=fit_pca(neutral, 4), expression=fit_pca(deltas, 5))
    identity_coefficients, expression_coefficients = rng.normal(size=(2, 4)), rng.normal(size=(2, 5))
    expected = head.identity.reconstruct(identity_coefficients) + head.expression.reconstruct(expression_coefficients)
    np.testing.assert_array_equal(head.vertices(identity_coefficients, expression_coefficients), expected)
    # A posed training registration is recovered by its identity and expression projections.
    recovered = head.vertices(head.identity.project(neutral[4]), head.expression.project(deltas[13]))
    assert np.abs(recovered - posed[13]).max() < 1e-4

    for target in (tmp_path / "head", tmp_path / "head.npz"):
        head.save(target)
        loaded = HeadPCA.load(target)
        np.testing.assert_array_equal(loaded.identity.basis, head.identity.basis)
        np.testing.assert_array_equal(loaded.expression.mean, head.expression.mean)
    assert LinearShapeModel.load(tmp_path / "head" / "expression.npz").components == 5


def test_load_of_missing_or_corrupt_file_names_the_file(rng, tmp_path):
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"PK\x03\x04 not really a zip archive")
    missing_key = tmp_path / "missing_key.npz"
    np.savez(missing_key, mean=np.zeros((4, 3), np.float32))
    wrong_shape = tmp_path / "wrong_shape.npz"
    np.savez(wrong_shape, mean=np.zeros((4, 3), np.float32), basis=np.zeros((2, 5, 3), np.float32))
    truncated = tmp_path / "truncated.npz"
    fit_pca(low_rank_samples(rng, count=8, vertices=300, rank=4), 4).save(truncated)
    truncated.write_bytes(truncated.read_bytes()[:-200])
    damaged = tmp_path / "damaged.npz"
    fit_pca(low_rank_samples(rng, count=8, vertices=300, rank=4), 4).save(damaged)
    payload = bytearray(damaged.read_bytes())
    payload[len(payload) // 3:len(payload) // 3 + 50] = bytes(50)  # inside basis.npy: fails its CRC when read
    damaged.write_bytes(bytes(payload))
    for path, problem in [
        (tmp_path / "absent.npz", "not found"),
        (garbage, "not a readable npz"),
        (missing_key, "missing array 'basis'"),
        (wrong_shape, "basis must be (C, 4, 3)"),
        (truncated, "not a readable npz"),
        (damaged, "unreadable array"),
    ]:
        with pytest.raises(ValueError) as raised:
            LinearShapeModel.load(path)
        message = str(raised.value)
        assert str(path) in message and problem in message and "\n" not in message
    with pytest.raises(ValueError, match="identity_mean"):
        HeadPCA.load(missing_key)


def test_baselines_the_data_cannot_make_fail_with_the_reason_and_leave_no_stale_file(tmp_path, monkeypatch):
    """One training subject: no PCA of one identity; each baseline's entry says why, and a
    file an earlier run left is removed rather than passed off as this run's."""
    layout, subjects = sphere_project(tmp_path)
    # The toy spheres have no template model to place anchors from: four fixed vertices.
    monkeypatch.setattr(train_pca, "training_anchors", lambda *_: types.SimpleNamespace(vertex_ids=np.arange(0, 400, 100), count=4))
    params = TrainPcaParams(identity_components=2, expression_components=2, local_components=2)
    anchors = IdentityModelParams(anchors=4, symmetric=False)
    fitted = fit_baselines(layout, subjects, params, anchors)
    assert {"identity_components", "expression_components"} <= set(fitted["global_pca"])
    assert layout.pca_model("local_pca").exists()
    alone = fit_baselines(layout, subjects[:1], params, anchors)
    for name in ("global_pca", "local_pca"):
        assert "at least 2 samples" in alone[name]["error"] and "1 subjects, 1 expression scans" in alone[name]["error"]
        assert not layout.pca_model(name).exists()
