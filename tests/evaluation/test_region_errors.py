"""The whole-head error split into the face, the rest the depth map saw and the unseen
rest, on a sphere whose regions and distances are known."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from nphm_core.evaluation.region_errors import global_member_share, head_regions, region_distances, two_way_distances
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT
from nphm_core.models.anchors import choose_anchors
from nphm_core.models.config import IdentityModelParams
from nphm_core.models.identity_network import IdentityNetwork

RADIUS = 0.4


def _sphere(radius: float = RADIUS) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=4, radius=radius)


def test_regions_are_disjoint_and_follow_the_face_and_the_observed_side():
    sphere = _sphere()
    points = np.asarray(trimesh.sample.sample_surface(sphere, 4000, seed=0)[0])
    registration = sphere.vertices
    face_mask = registration[:, 2] > 0.3  # the front cap
    observed = points[points[:, 2] > 0.0]  # the depth map saw the front half
    regions = head_regions(points, registration, face_mask, observed)
    stacked = np.stack([regions[name] for name in ("face", "seen", "unseen")])
    head = points[:, 1] > registration[face_mask, 1].min() - 0.1
    assert (stacked.sum(axis=0) == head).all(), "the three regions split the head region exactly"
    assert (points[regions["unseen"], 2] <= 0.0).all(), "nothing of the observed front half is unseen"
    assert (points[regions["seen"], 2] > -0.013).all() and regions["seen"].sum() > 100
    assert (points[regions["face"], 2] > 0.25).all()


def test_region_distances_give_the_offset_of_a_grown_sphere_in_mm():
    points = np.asarray(trimesh.sample.sample_surface(_sphere(), 3000, seed=1)[0])
    back = points[:, 2] < 0.0
    regions = {"face": ~back, "seen": np.zeros(len(points), bool), "unseen": back}
    grown = _sphere(RADIUS + 0.004)  # 1 mm at 250 mm per unit
    distances = region_distances(points, regions, grown.vertices, grown.faces)
    assert abs(distances["face"] - 0.004 * MM_PER_CANONICAL_UNIT) < 0.1
    assert abs(distances["unseen"] - 0.004 * MM_PER_CANONICAL_UNIT) < 0.1
    assert np.isnan(distances["seen"])


def test_two_way_distances_tell_a_grown_surface_from_an_extra_one():
    """A model 1 mm out reads 1 mm both ways; a model with a patch the scan lacks reads
    0 from the scan and the patch's distance from the model, in the patch's region only."""
    scan = np.asarray(trimesh.sample.sample_surface(_sphere(), 4000, seed=2)[0])
    scan_regions = {"front": scan[:, 2] > 0.0, "back": scan[:, 2] <= 0.0}
    grown = scan * (RADIUS + 0.004) / RADIUS
    both = two_way_distances(scan, scan_regions, grown, {"front": grown[:, 2] > 0.0, "back": grown[:, 2] <= 0.0})
    for region in ("front", "back"):
        assert all(abs(both[region][side] - 1.0) < 0.05 for side in ("scan_to_model", "model_to_scan"))

    patch = np.random.default_rng(3).uniform(-0.05, 0.05, (500, 3)) + [0.0, 0.0, -RADIUS - 0.04]  # 10 mm behind
    model = np.concatenate([scan, patch])
    model_regions = {"front": model[:, 2] > 0.0, "back": model[:, 2] <= 0.0}
    extra = two_way_distances(scan, scan_regions, model, model_regions)
    assert extra["front"]["scan_to_model"] == 0.0 and extra["front"]["model_to_scan"] == 0.0
    assert extra["back"]["scan_to_model"] == 0.0 and extra["back"]["model_to_scan"] > 0.5


def test_the_global_member_decides_only_far_from_every_anchor():
    sphere = _sphere()
    front = sphere.vertices[:, 2] > 0.2
    layout = choose_anchors(sphere.vertices, front, 6, False, face=front)
    torch.manual_seed(0)
    config = IdentityModelParams(anchors=6, symmetric=False, hidden=16, global_dim=4, local_dim=4, pos_hidden=8)
    network = IdentityNetwork(config, layout, layout.template_positions)
    code = torch.zeros(network.code_dim)
    points = np.concatenate([layout.template_positions, -layout.template_positions * 3.0])
    regions = {"face": np.arange(len(points)) < 6, "seen": np.zeros(len(points), bool), "unseen": np.arange(len(points)) >= 6}
    share = global_member_share(network, code, points, regions)
    assert share["face"] < 0.05 and share["unseen"] > 0.9 and np.isnan(share["seen"])
