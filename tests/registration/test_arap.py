import numpy as np
import torch
import trimesh
from conftest import random_rotation

from nphm_core.geometry.normals import vertex_normals
from nphm_core.geometry.units import NPHM_UNITS_PER_METRE
from nphm_core.registration.arap import arap_energy, best_rotations, directed_edges, rotated_rest_edges
from nphm_core.registration.arap_refine import refine, registration_topology
from nphm_core.registration.config import ArapRefineParams
from nphm_core.registration.flame_fit import ScanTarget
from nphm_core.scans.morphable import Region


def test_arap_energy_is_zero_for_a_rigid_motion(rng):
    mesh = trimesh.creation.icosphere(subdivisions=3)
    rest = torch.as_tensor(np.asarray(mesh.vertices))
    edges = torch.as_tensor(directed_edges(np.asarray(mesh.faces)))
    rotation = torch.as_tensor(random_rotation(rng))
    moved = rest @ rotation.T + torch.as_tensor([0.3, -2.0, 5.0])
    rotations = best_rotations(rest, moved, edges)
    np.testing.assert_allclose(rotations.numpy(), np.broadcast_to(rotation.numpy(), rotations.shape), atol=1e-9)
    assert arap_energy(moved, rotated_rest_edges(rest, rotations, edges), edges).item() < 1e-18
    bent = moved.clone()
    bent[:, 0] += 0.2 * bent[:, 1] ** 2
    assert arap_energy(bent, rotated_rest_edges(rest, best_rotations(rest, bent, edges), edges), edges).item() > 1e-3


def test_best_rotations_are_proper_and_beat_identity(rng):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    rest = torch.as_tensor(np.asarray(mesh.vertices))
    deformed = rest + 0.05 * torch.as_tensor(rng.normal(size=rest.shape))
    edges = torch.as_tensor(directed_edges(np.asarray(mesh.faces)))
    rotations = best_rotations(rest, deformed, edges)
    np.testing.assert_allclose(torch.linalg.det(rotations).numpy(), 1.0, atol=1e-9)
    identity = torch.eye(3, dtype=rest.dtype).expand_as(rotations)
    fitted, unturned = (rotated_rest_edges(rest, r, edges) for r in (rotations, identity))
    assert arap_energy(deformed, fitted, edges) <= arap_energy(deformed, unturned, edges)


def test_refinement_lowers_the_data_term_and_keeps_the_border(synthetic_head):
    model = synthetic_head
    topology = registration_topology(model, 1)
    assert topology.face_mask.sum() > (model.vertex_regions == Region.FACE).sum()
    rng = np.random.default_rng(0)
    truth = NPHM_UNITS_PER_METRE * model.vertices(rng.normal(size=model.num_shape))
    target_vertices = topology.upsample(truth, model)
    target = ScanTarget(target_vertices, vertex_normals(target_vertices, topology.faces), model.landmarks(truth))
    start = topology.upsample(NPHM_UNITS_PER_METRE * model.v_template, model)  # the mean head: ~mm off
    result = refine(start, topology, target, ArapRefineParams(rounds=3, lbfgs_iterations=10, cutoff_mm=10.0))
    assert result.data_after_mm < 0.5 * result.data_before_mm
    border = topology.face_mask & ~topology.free
    np.testing.assert_allclose(result.vertices[border], start[border], atol=1e-12)
    np.testing.assert_allclose(result.vertices[~topology.face_mask], start[~topology.face_mask], atol=1e-12)


def test_arap_energy_matches_a_sum_over_edges(rng):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    rest = torch.as_tensor(np.asarray(mesh.vertices))
    deformed = rest + 0.1 * torch.as_tensor(rng.normal(size=rest.shape))
    edges = torch.as_tensor(directed_edges(np.asarray(mesh.faces)))
    rotations = torch.as_tensor(np.stack([random_rotation(rng) for _ in range(len(rest))]))
    naive = sum(
        float(np.sum((deformed[v] - deformed[u] - rotations[v] @ (rest[v] - rest[u])).numpy() ** 2))
        for v, u in edges.tolist()
    )
    assert len(edges) == 2 * len(mesh.edges_unique)
    np.testing.assert_allclose(arap_energy(deformed, rotated_rest_edges(rest, rotations, edges), edges).item(), naive, rtol=1e-12)
