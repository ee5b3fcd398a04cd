"""Where a whole-head error comes from: a held-out scan's distance to a reconstruction in the
face, in the rest of the head its depth map saw, and in the part it did not see.

The ``evaluate`` stage scores the face and the whole head (:mod:`~nphm_core.geometry.regions`);
fitted to one frontal depth map, most of a head (the back, the top, under the chin) is
never observed, so its whole-head figure mixes how well a model fits what it saw with
what its prior puts where it saw nothing. This splits the second region in two, and for a
model of local members also gives the global member's blend share in each region: far
from every anchor the global member alone decides the shape.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.geometry.regions import region_masks
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT
from nphm_core.models.identity_network import IdentityNetwork
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.scans.scan_io import load_scan

SEEN_DISTANCE_MM = 3.0
"""A scan point within this distance of a depth-map point counts as seen (about twice the
depth points' spacing at the protocol's 5000 points on a face)."""

REGIONS = ("face", "seen", "unseen")
"""Disjoint parts of the head region: the face, the rest of what the depth map saw, the rest."""


def head_regions(
    points: np.ndarray, registration: np.ndarray, face_mask: np.ndarray, observed: np.ndarray
) -> dict[str, np.ndarray]:
    """:data:`REGIONS` -> (N,) bool masks of scan points, disjoint, covering the head region.

    Args:
        points: (N, 3) scan surface samples, canonical frame, NPHM units.
        registration: (V, 3) the subject's registration, same frame.
        face_mask: (V,) bool, the registration topology's face region.
        observed: (M, 3) the depth map's points the fits saw, same frame.
    """
    masks = region_masks(points, registration, face_mask)
    near = cKDTree(observed).query(points, workers=-1)[0] * MM_PER_CANONICAL_UNIT < SEEN_DISTANCE_MM
    rest = masks["head"] & ~masks["face"]
    return {"face": masks["face"], "seen": rest & near, "unseen": rest & ~near}


def scan_regions(layout: Layout, scan_id: ScanId, points: np.ndarray, face_mask: np.ndarray) -> dict[str, np.ndarray]:
    """:func:`head_regions` of a held-out scan's ``points`` (N, 3), read with the subject's
    registration and the depth map's points its fits saw from ``layout``'s artifacts."""
    observed = np.load(layout.evaluation_input(scan_id))["points"]
    return head_regions(points, load_scan(layout.registration(scan_id)).vertices, face_mask, observed)


def region_distances(points: np.ndarray, regions: dict[str, np.ndarray], vertices: np.ndarray, faces: np.ndarray) -> dict[str, float]:
    """Mean distance (mm) from the scan points of each region to a reconstruction's surface
    (one-sided: scan to reconstruction); NaN for an empty region.

    Args:
        points: (N, 3) scan samples, canonical frame, NPHM units.
        regions: name -> (N,) bool, from :func:`head_regions`.
        vertices, faces: the reconstruction, (V, 3) float and (F, 3) int, same frame.
    """
    _, distance, _ = closest_points(MeshRaycaster(vertices, faces), points)
    distance_mm = distance * MM_PER_CANONICAL_UNIT
    return {name: float(distance_mm[mask].mean()) if mask.any() else float("nan") for name, mask in regions.items()}


def two_way_distances(
    scan_points: np.ndarray, scan_regions: dict[str, np.ndarray], model_points: np.ndarray, model_regions: dict[str, np.ndarray]
) -> dict[str, dict[str, float]]:
    """Per region, the mean one-sided distances (mm) between a scan and a reconstruction,
    both as surface samples: ``scan_to_model`` (how far the scan's surface is from the
    model's: what the model misses or misplaces) and ``model_to_scan`` (how far the
    model's surface in that region is from the scan's: surface the scan does not have).
    Their average is close to the region's L1-Chamfer (which matches each side within the
    region only; here the other side is whole, so a region's border adds nothing); NaN
    where a side has no points.

    Args:
        scan_points, model_points: (N, 3) and (M, 3) samples, canonical frame, NPHM units.
        scan_regions, model_regions: the same region names -> (N,) and (M,) bool masks.
    """
    scan_to_model = cKDTree(model_points).query(scan_points, workers=-1)[0] * MM_PER_CANONICAL_UNIT
    model_to_scan = cKDTree(scan_points).query(model_points, workers=-1)[0] * MM_PER_CANONICAL_UNIT

    def mean(values: np.ndarray, mask: np.ndarray) -> float:
        return float(values[mask].mean()) if mask.any() else float("nan")

    return {
        name: {"scan_to_model": mean(scan_to_model, scan_regions[name]), "model_to_scan": mean(model_to_scan, model_regions[name])}
        for name in scan_regions
    }


def global_member_share(network: IdentityNetwork, code: torch.Tensor, points: np.ndarray, regions: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean blend weight of the global member at the scan points of each region (0: local
    members alone, 1: the global member alone); NaN for an empty region.

    Args:
        network: the identity network.
        code: (D,) the fitted identity code.
        points: (N, 3) scan samples, canonical frame, NPHM units.
        regions: name -> (N,) bool.
    """
    with torch.no_grad():
        codes = code[None].to(torch.float32)
        weights = network.blend_weights(torch.as_tensor(points[None], dtype=torch.float32), network.anchor_positions(codes))[0]
    share = weights[:, -1].numpy()
    return {name: float(share[mask].mean()) if mask.any() else float("nan") for name, mask in regions.items()}
