"""Identity network: code layout, blending, mirrored members, sparse = dense, eikonal gradients, init."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from nphm_core.models.anchors import AnchorLayout, choose_anchors
from nphm_core.models.config import PAPER_IDENTITY, IdentityModelParams
from nphm_core.models.identity_network import IdentityNetwork, autograd_sdf_with_gradient, sdf_with_gradient

SMALL = IdentityModelParams(global_dim=16, local_dim=8, hidden=32, layers=4, skip_layer=2, pos_hidden=32)
TINY = IdentityModelParams(global_dim=4, local_dim=3, hidden=8, layers=3, skip_layer=1, pos_hidden=8)
HEAD_RADII = np.array([0.3, 0.45, 0.35])
HEAD_CENTRE = np.array([0.0, 0.0, -0.1])
VALUE_TOLERANCE = 1e-4  # NPHM units (0.025 mm), and at most 1e-3 of the largest |sdf|
GRADIENT_TOLERANCE = 2e-3  # norm of the gradient difference (gradients have norm ~1)


@functools.cache
def head_template(count: int = 3000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Head-like ellipsoid surface points, exactly mirror-symmetric about x = 0.

    The right half is sampled and mirrored, and a ring lies on x = 0, so every anchor's
    mirror partner is its exact mirror image. Returns vertices (V, 3), eligible (V,)
    and face (V,) masks (face: z > 0.1), NPHM units.
    """
    rng = np.random.default_rng(7)
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * HEAD_RADII + HEAD_CENTRE
    right = points[points[:, 0] > 0.02]
    angle = np.linspace(0.0, 2.0 * np.pi, 120, endpoint=False)
    ring = np.stack([0.0 * angle, HEAD_RADII[1] * np.cos(angle), HEAD_RADII[2] * np.sin(angle)], axis=1) + HEAD_CENTRE
    vertices = np.concatenate([right, right * np.array([-1.0, 1.0, 1.0]), ring])
    return vertices, np.ones(len(vertices), dtype=bool), vertices[:, 2] > 0.1


def head_layout(count: int, symmetric: bool) -> AnchorLayout:
    """K = ``count`` anchors on the head template; 0 gives NPM (no local anchors)."""
    vertices, eligible, face = head_template()
    return choose_anchors(vertices, eligible, max(count, 1), symmetric, face=face)


def make_network(
    config: IdentityModelParams, count: int, symmetric: bool, seed: int = 0, moved_anchors: bool = False
) -> IdentityNetwork:
    """Network on the head layout; ``moved_anchors`` gives MLP_pos a random last layer (anchors move with z_glob)."""
    torch.manual_seed(seed)
    layout = head_layout(count, symmetric)
    network = IdentityNetwork(config, layout, layout.template_positions)
    if moved_anchors and network.position_mlp is not None:
        with torch.no_grad():
            network.position_mlp[-1].weight.normal_(0.0, 0.02)
    return network


def head_points(subjects: int, count: int, seed: int = 0) -> torch.Tensor:
    """(B, N, 3) float32: 80 % on the template surface + N(0, 0.01), 20 % uniform in the padded box."""
    rng = np.random.default_rng(seed)
    vertices = head_template()[0]
    near_count = int(0.8 * count)
    low, high = vertices.min(axis=0) - 0.1, vertices.max(axis=0) + 0.1
    batches = []
    for _ in range(subjects):
        near = vertices[rng.integers(len(vertices), size=near_count)] + rng.normal(scale=0.01, size=(near_count, 3))
        batches.append(np.concatenate([near, rng.uniform(low, high, size=(count - near_count, 3))]))
    return torch.from_numpy(np.stack(batches)).float()


def random_codes(network: IdentityNetwork, subjects: int, std: float = 0.1, seed: int = 0) -> torch.Tensor:
    """Codes with N(0, std) entries (0.1: about the size of trained codes)."""
    return std * torch.randn(subjects, network.code_dim, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("count", [0, 39])
def test_code_layout_and_feature_shapes(count):
    network = make_network(SMALL, count, symmetric=True)
    glob, local = SMALL.global_dim, SMALL.local_dim
    assert network.code_dim == glob + (count + 1) * local
    codes = random_codes(network, 3)
    z_glob, z_local, z_member = network.split_code(codes)
    assert z_glob.shape == (3, glob) and z_local.shape == (3, count, local) and z_member.shape == (3, local)
    assert torch.equal(torch.cat([z_glob, z_local.flatten(1), z_member], dim=1), codes)
    anchors = network.anchor_positions(codes)
    assert anchors.shape == (3, count, 3)
    features = network.identity_features(codes)
    assert features.shape == (3, glob + count * local + 3 * count)
    assert torch.equal(features[:, glob + count * local :], anchors.flatten(1))
    first, second = network.symmetry_pairs()
    assert len(first) == len(second) == (16 if count == 39 else 0)
    partner = torch.as_tensor(network.layout.partner)
    assert torch.equal(partner[first], second) and torch.equal(partner[second], first)
    with pytest.raises(ValueError):
        network.split_code(codes[:, 1:])


def test_initial_anchors_are_the_mean_anchors():
    network = make_network(SMALL, 12, symmetric=True)
    anchors = network.anchor_positions(random_codes(network, 2))
    assert torch.equal(anchors, network.mean_anchor_positions.expand(2, -1, -1))


@pytest.mark.parametrize("count", [0, 12])
def test_blend_weights_sum_to_one_and_the_global_member_takes_over_far_away(count):
    network = make_network(SMALL, count, symmetric=True)
    codes = random_codes(network, 2)
    anchors = network.anchor_positions(codes)
    near = head_points(2, 200)
    far = 3.0 * torch.nn.functional.normalize(torch.randn(2, 50, 3), dim=-1)
    for points in (near, far):
        weights = network.blend_weights(points, anchors)
        assert weights.shape == (2, points.shape[1], count + 1)
        torch.testing.assert_close(weights.sum(dim=-1), torch.ones(2, points.shape[1]), rtol=0.0, atol=1e-6)
    assert (network.blend_weights(far, anchors)[..., -1] > 1.0 - 1e-6).all()
    if count:
        assert (network.blend_weights(near, anchors)[..., -1] < 1e-3).float().mean() > 0.75


@pytest.mark.parametrize("dense", [False, True])
def test_mirrored_members_give_a_mirrored_sdf(dense):
    network = make_network(SMALL, 12, symmetric=True)
    layout = network.layout
    axis_members = np.unique(layout.member[layout.partner < 0]).tolist() + [layout.members]
    with torch.no_grad():
        # Axis and global members made independent of x: the SDF's symmetry then rests on
        # the pairs, each of whose shared MLPs sees the mirrored side through negated x.
        network.weights[0][axis_members, 0] = 0.0
        network.weights[SMALL.skip_layer][axis_members, SMALL.hidden] = 0.0
    codes = random_codes(network, 2)
    _, z_local, _ = network.split_code(codes)
    first, second = network.symmetry_pairs()
    z_local[:, second] = z_local[:, first]
    points = head_points(2, 400)
    mirror = torch.tensor([-1.0, 1.0, 1.0])
    with torch.no_grad():
        sdf = network(points, codes, dense=dense)
        torch.testing.assert_close(network(points * mirror, codes, dense=dense), sdf, rtol=0.0, atol=1e-5)
        z_local[:, second[0]] += 0.1
        assert (network(points * mirror, codes, dense=dense) - network(points, codes, dense=dense)).abs().max() > 1e-3


@pytest.mark.parametrize(("count", "symmetric"), [(0, False), (12, True), (12, False), (39, True), (39, False)])
def test_sparse_matches_dense(count, symmetric):
    network = make_network(SMALL, count, symmetric, moved_anchors=True)
    points = head_points(2, 500)
    codes = random_codes(network, 2)
    dense_sdf, dense_gradient = sdf_with_gradient(network, points, codes, create_graph=False, dense=True)
    sparse_sdf, sparse_gradient = sdf_with_gradient(network, points, codes, create_graph=False)
    value_error = (sparse_sdf - dense_sdf).abs().max()
    assert value_error <= min(VALUE_TOLERANCE, 1e-3 * dense_sdf.abs().max())
    assert (sparse_gradient - dense_gradient).norm(dim=-1).max() <= GRADIENT_TOLERANCE
    if count:
        # The comparison is sensitive: a coarse threshold visibly departs from dense.
        coarse_config = SMALL.model_copy(update={"sparse_threshold": 1e-2})
        coarse = IdentityNetwork(coarse_config, network.layout, network.layout.template_positions)
        coarse.load_state_dict(network.state_dict())
        with torch.no_grad():
            assert (coarse(points, codes) - dense_sdf).abs().max() > 10 * VALUE_TOLERANCE
    else:
        assert value_error <= 1e-6


def test_sparse_path_evaluates_few_members_near_the_surface():
    network = make_network(SMALL, 39, symmetric=True)
    points = head_points(2, 1000)[:, :800]  # the near-surface share
    active = network.active_members(points, random_codes(network, 2))
    assert active.shape == (2, 800) and active.min() >= 1
    assert active.sum() < 0.3 * (network.anchor_count + 1) * active.numel()


def _stencil_active_members(network, points, codes, step):
    """(B, N, 7) active member counts at a point and its six central-difference neighbours."""
    counts = [network.active_members(points, codes)]
    for axis in range(3):
        for sign in (1.0, -1.0):
            offset = torch.zeros(3, dtype=points.dtype)
            offset[axis] = sign * step
            counts.append(network.active_members(points + offset, codes))
    return torch.stack(counts, dim=-1)


@pytest.mark.parametrize("dense", [False, True])
def test_gradient_matches_central_differences(dense):
    network = make_network(SMALL, 12, symmetric=True, moved_anchors=True).double()
    points = head_points(2, 60).double()
    codes = random_codes(network, 2).double()
    _, gradient = sdf_with_gradient(network, points, codes, create_graph=False, dense=dense)
    step = 1e-5
    difference = torch.zeros_like(points)
    with torch.no_grad():
        for axis in range(3):
            offset = torch.zeros(3, dtype=torch.float64)
            offset[axis] = step
            ahead = network(points + offset, codes, dense=dense)
            behind = network(points - offset, codes, dense=dense)
            difference[..., axis] = (ahead - behind) / (2 * step)
    # The sparse SDF is smooth between changes of its member sets: skip stencils across one.
    smooth = (_stencil_active_members(network, points, codes, step).diff(dim=-1) == 0).all(dim=-1)
    assert smooth.float().mean() > 0.9
    torch.testing.assert_close(gradient[smooth], difference[smooth], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("dense", [False, True])
def test_eikonal_loss_double_backward_matches_finite_differences(dense):
    network = make_network(TINY, 3, symmetric=True, moved_anchors=True).double()
    layer_weight = network.weights[1].detach().clone()
    position_weight = network.position_mlp[-1].weight.detach().clone()
    names = ("weights.1", "position_mlp.4.weight")

    def eikonal_loss(layer, position, points, codes):
        def functional_network(points, codes, dense):
            replaced = dict(zip(names, (layer, position)))
            return torch.func.functional_call(network, replaced, (points, codes), {"dense": dense})

        sdf, gradient = sdf_with_gradient(functional_network, points, codes, create_graph=True, dense=dense)
        return sdf.abs().mean() + (gradient.norm(dim=-1) - 1.0).square().mean()

    points = head_points(2, 5, seed=3).double()
    codes = random_codes(network, 2, std=0.3).double()
    inputs = tuple(t.requires_grad_(True) for t in (layer_weight, position_weight, points, codes))
    assert torch.autograd.gradcheck(eikonal_loss, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize(("count", "symmetric"), [(0, False), (12, True), (39, False)])
def test_explicit_gradient_matches_autograd_double_backward(count, symmetric):
    # The training loss's sdf and gradient terms, their gradients to every parameter,
    # the codes and the points: the explicit path against autograd on the same sparse forward.
    network = make_network(SMALL, count, symmetric, moved_anchors=True).double()
    points = head_points(2, 300, seed=5).double().requires_grad_(True)
    codes = random_codes(network, 2).double().requires_grad_(True)
    normals = torch.nn.functional.normalize(torch.randn(2, 300, 3, dtype=torch.float64), dim=-1)
    leaves = [*network.parameters(), codes, points]

    def loss_and_grads(path):
        sdf, gradient = path(network, points, codes, create_graph=True)
        normal_term = (1.0 - torch.nn.functional.cosine_similarity(gradient, normals, dim=-1)).mean()
        loss = sdf.abs().mean() + (gradient.norm(dim=-1) - 1.0).square().mean() + normal_term
        grads = torch.autograd.grad(loss, leaves, allow_unused=True)
        return sdf.detach(), gradient.detach(), grads

    explicit = loss_and_grads(sdf_with_gradient)
    reference = loss_and_grads(autograd_sdf_with_gradient)
    torch.testing.assert_close(explicit[0], reference[0], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(explicit[1], reference[1], rtol=1e-8, atol=1e-10)
    for explicit_grad, reference_grad in zip(explicit[2], reference[2]):
        assert (explicit_grad is None) == (reference_grad is None)
        if reference_grad is not None:
            torch.testing.assert_close(explicit_grad, reference_grad, rtol=1e-7, atol=1e-9)
    assert all(grad.abs().max() > 0 for grad in reference[2][-2:])  # codes and points


def test_explicit_gradient_passes_gradcheck():
    network = make_network(TINY, 3, symmetric=True, moved_anchors=True).double()
    points = head_points(2, 5, seed=3).double().requires_grad_(True)
    codes = random_codes(network, 2, std=0.3).double().requires_grad_(True)

    def eikonal_loss(points, codes):
        sdf, gradient = network.sdf_and_gradient(points, codes)
        return sdf.abs().mean() + (gradient.norm(dim=-1) - 1.0).square().mean()

    assert torch.autograd.gradcheck(eikonal_loss, (points, codes), eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize(("count", "symmetric"), [(0, False), (39, True), (39, False)])
def test_geometric_init_approximates_the_sphere(count, symmetric):
    config = IdentityModelParams(**PAPER_IDENTITY)
    network = make_network(config, count, symmetric)
    centre = torch.tensor(config.init_centre)
    generator = torch.Generator().manual_seed(0)
    directions = torch.nn.functional.normalize(torch.randn(1, 2000, 3, generator=generator), dim=-1)
    radii = config.init_radius + 0.1 * (2.0 * torch.rand(1, 2000, 1, generator=generator) - 1.0)
    points = centre + radii * directions
    sdf, gradient = sdf_with_gradient(network, points, torch.zeros(1, network.code_dim), create_graph=False)
    assert (sdf - (radii[..., 0] - config.init_radius)).abs().max() < 0.05
    assert ((gradient.norm(dim=-1) - 1.0).abs() < 0.3).all()


def test_rejects_bad_arguments():
    layout = head_layout(12, symmetric=True)
    with pytest.raises(ValueError, match="sparse_threshold"):
        IdentityNetwork(SMALL.model_copy(update={"sparse_threshold": 0.1}), layout, layout.template_positions)
    with pytest.raises(ValueError, match="mean_anchor_positions"):
        IdentityNetwork(SMALL, layout, layout.template_positions[:5])
    network = IdentityNetwork(SMALL, layout, layout.template_positions)
    with pytest.raises(ValueError, match="points"):
        network(torch.zeros(3, 10, 3), torch.zeros(2, network.code_dim))
