"""ARAP refinement of the FLAME fit on an upsampled face (paper sec. 3.2, step 3).

The fitted model mesh's face region is upsampled by midpoint subdivision (``subdivisions``
1-to-4 levels; the rest of the head keeps the model's resolution), then per-vertex offsets
of the face region are optimised with L-BFGS against a point-to-plane data term (nearest
scan points, recomputed as the mesh moves), a landmark term and an ARAP term whose
per-vertex rotations are updated in closed form between L-BFGS rounds. The face region's
border stays where the FLAME fit put it, so the refined face joins the coarse head
without cracks. Every scan of every subject gets the same registration topology.

Frames and units: canonical NPHM frame on disk; energies in millimetres.
"""
from __future__ import annotations

import dataclasses
import json
import zlib

import numpy as np
import torch
from scipy.spatial import cKDTree

from nphm_core.geometry.subdivide import midpoint_subdivide
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT
from nphm_core.pipeline.atomic import write_npz
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.runner import SKIPPED, ItemRecord, fingerprint, read_report
from nphm_core.pipeline.threads import pin_threads
from nphm_core.registration.arap import arap_energy, best_rotations, directed_edges, rotated_rest_edges
from nphm_core.registration.config import ArapRefineParams
from nphm_core.registration.flame_fit import ScanTarget, distance_preview, scan_target
from nphm_core.scans.canonical import load_canonical_scan, read_canonical_transform
from nphm_core.scans.morphable import LANDMARKS_USED, MorphableModel, Region, template_model
from nphm_core.scans.previews import save_png
from nphm_core.scans.scan_io import Scan, load_scan, save_scan


@dataclasses.dataclass(frozen=True)
class RegistrationTopology:
    """The registration mesh every scan shares.

    faces: (F, 3) int64; the first ``num_model_vertices`` vertices are the model's, in its
    order, the rest are midpoints of the face region. face_mask: (N,) bool, the face
    region; free: (N,) bool, face vertices that may move (not on the region's border).
    landmark_corners: (68, 3) vertex ids and landmark_bary: (68, 3) weights of the
    landmark embedding; landmark_vertices: (68,) the nearest vertex to each landmark.
    """

    faces: np.ndarray
    num_model_vertices: int
    face_mask: np.ndarray
    free: np.ndarray
    landmark_corners: np.ndarray
    landmark_bary: np.ndarray
    levels: int

    def upsample(self, model_vertices: np.ndarray, model: MorphableModel) -> np.ndarray:
        """(N, 3) registration vertices interpolated from (V, 3) model-topology vertices."""
        return _subdivide_face(model, model_vertices, self.levels)[1]

    @property
    def landmark_vertices(self) -> np.ndarray:
        return self.landmark_corners[np.arange(68), self.landmark_bary.argmax(axis=1)]


def _face_faces(model: MorphableModel) -> np.ndarray:
    return (model.vertex_regions[model.faces] == Region.FACE).all(axis=1)


def _subdivide_face(model: MorphableModel, vertices: np.ndarray, levels: int) -> tuple[np.ndarray, np.ndarray]:
    on_face = _face_faces(model)
    face_faces, positions = model.faces[on_face], vertices
    for _ in range(levels):
        face_faces, positions = midpoint_subdivide(face_faces, positions)
    return np.concatenate([model.faces[~on_face], face_faces]), positions


def registration_topology(model: MorphableModel, levels: int) -> RegistrationTopology:
    """The topology of ``model`` with its face region subdivided ``levels`` times (cheap)."""
    faces, positions = _subdivide_face(model, model.v_template, levels)
    coarse_faces = int((~_face_faces(model)).sum())
    face_faces = faces[coarse_faces:]
    face_mask = np.zeros(len(positions), dtype=bool)
    face_mask[np.unique(face_faces)] = True
    edges = np.sort(np.concatenate([face_faces[:, [0, 1]], face_faces[:, [1, 2]], face_faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    free = face_mask.copy()
    free[np.unique(unique[counts == 1])] = False  # the region's border stays put
    corners = model.faces[model.landmark_faces]
    return RegistrationTopology(faces, model.num_vertices, face_mask, free, corners, model.landmark_bary.copy(), levels)


@dataclasses.dataclass
class Refinement:
    vertices: np.ndarray  # (N, 3) canonical frame
    losses: dict[str, float]
    data_before_mm: float
    data_after_mm: float


def refine(initial: np.ndarray, topology: RegistrationTopology, target: ScanTarget, params: ArapRefineParams) -> Refinement:
    """Refine ``initial`` (N, 3, canonical) against a scan; see the module docstring."""
    rest = torch.as_tensor(initial * MM_PER_CANONICAL_UNIT, dtype=torch.float64)
    free = torch.as_tensor(np.flatnonzero(topology.free))
    face_ids = np.flatnonzero(topology.face_mask)
    face_faces = topology.faces[topology.face_mask[topology.faces].all(axis=1)]
    edges = torch.as_tensor(directed_edges(face_faces))
    tree = cKDTree(target.points * MM_PER_CANONICAL_UNIT)
    scan_points = torch.as_tensor(target.points * MM_PER_CANONICAL_UNIT)
    scan_normals = torch.as_tensor(target.normals)
    landmarks = torch.as_tensor(target.landmarks * MM_PER_CANONICAL_UNIT)
    valid_landmarks = torch.isfinite(landmarks).all(-1)
    used = torch.zeros(68, dtype=torch.bool)
    used[LANDMARKS_USED] = True
    valid_landmarks &= used
    landmarks = torch.nan_to_num(landmarks)
    corners = torch.as_tensor(topology.landmark_corners)
    bary = torch.as_tensor(topology.landmark_bary)
    face_index = torch.as_tensor(face_ids)

    offsets = torch.zeros(len(free), 3, dtype=torch.float64, requires_grad=True)

    def positions() -> torch.Tensor:
        return rest.index_add(0, free, offsets)

    def data_term(current: torch.Tensor, pairs: tuple, widen: float = 1.0) -> torch.Tensor:
        points, normals, valid = pairs
        distance = ((current[face_index] - points) * normals).sum(-1)
        scale = params.robust_mm * widen
        robust = distance**2 / (distance**2 + scale**2) * scale
        return (robust * valid).sum() / valid.sum().clamp(min=1)

    def pairs_for(current: torch.Tensor, widen: float = 1.0) -> tuple:
        """Each face vertex's nearest scan point, its normal, and whether it is within the cut-off."""
        distance, nearest = tree.query(current[face_index].detach().numpy(), workers=-1)
        nearest = torch.as_tensor(nearest)
        return scan_points[nearest], scan_normals[nearest], torch.as_tensor(distance < params.cutoff_mm * widen)

    def landmark_term(current: torch.Tensor) -> torch.Tensor:
        predicted = torch.einsum("lkc,lk->lc", current[corners], bary)
        error = (predicted - landmarks).abs().sum(-1)
        return (error * valid_landmarks).sum() / valid_landmarks.sum().clamp(min=1)

    optimiser = torch.optim.LBFGS([offsets], lr=1.0, max_iter=params.lbfgs_iterations, line_search_fn="strong_wolfe")
    with torch.no_grad():
        before = data_term(rest, pairs_for(rest)).item()
    terms: dict[str, torch.Tensor] = {}
    for round_index in range(params.rounds):
        # Coarse to fine: wide cut-off and robust scale first, so that regions the FLAME fit
        # left several millimetres off are pulled in before the final, tight ones apply.
        widen = params.anneal ** (1.0 - round_index / max(params.rounds - 1, 1))
        with torch.no_grad():
            current = positions()
            # Rotations and pairs hold for the round: their gathers are done once here,
            # not in every one of L-BFGS's evaluations.
            edge_targets = rotated_rest_edges(rest, best_rotations(rest, current, edges), edges)
            pairs = pairs_for(current, widen)

        def closure() -> torch.Tensor:
            optimiser.zero_grad()
            current = positions()
            terms.update(
                data=params.data_weight * data_term(current, pairs, widen),
                landmark=params.landmark_weight * landmark_term(current),
                arap=params.arap_weight * arap_energy(current, edge_targets, edges) / len(edges),
            )
            loss = sum(terms.values())
            loss.backward()
            return loss

        optimiser.step(closure)
    with torch.no_grad():
        final = positions()
        after = data_term(final, pairs_for(final)).item()
    return Refinement(
        vertices=final.numpy() / MM_PER_CANONICAL_UNIT,
        losses={name: float(value.item()) for name, value in terms.items()},
        data_before_mm=before,
        data_after_mm=after,
    )


def write_topology(layout: Layout, topology: RegistrationTopology) -> None:
    """The shared registration topology: faces, face mask, landmark embedding and vertices."""
    write_npz(
        layout.registration_topology(),
        faces=topology.faces,
        face_mask=topology.face_mask,
        landmark_corners=topology.landmark_corners,
        landmark_bary=topology.landmark_bary,
        landmark_vertices=topology.landmark_vertices,
        num_model_vertices=np.array(topology.num_model_vertices),
    )


@dataclasses.dataclass(frozen=True)
class ArapRefineStep:
    """Picklable per-scan work of the ``arap_refine`` stage."""

    layout: Layout
    params: ArapRefineParams
    seed: int
    threads: int = 1

    def __call__(self, scan_id: ScanId) -> dict:
        pin_threads(self.threads)
        model = template_model(self.layout)
        topology = registration_topology(model, self.params.subdivisions)
        initial = topology.upsample(load_scan(self.layout.flame_mesh(scan_id)).vertices, model)
        rng = np.random.default_rng([self.seed, zlib.crc32(str(scan_id).encode())])
        scan = load_canonical_scan(self.layout, scan_id)
        target = scan_target(self.layout, scan_id, scan, read_canonical_transform(self.layout, scan_id), self.params.scan_points, rng)
        result = refine(initial, topology, target, self.params)
        save_scan(self.layout.registration(scan_id), Scan(vertices=result.vertices, faces=topology.faces))
        save_png(
            self.layout.preview("arap_refine", scan_id),
            distance_preview(scan, result.vertices, topology.faces, max_mm=1.5),
        )
        return {"data_before_mm": result.data_before_mm, "data_after_mm": result.data_after_mm, **result.losses}


def refinement_items(layout: Layout) -> tuple[dict[ScanId, str], list[ItemRecord]]:
    """The scans of every subject whose FLAME fit succeeded (each with a fingerprint of that
    fit), and skip records, with the fit's reason, for the subjects it failed."""
    items, skipped = {}, []
    for record in read_report(layout, "flame_fit").records:
        if record.ok:
            scans = json.loads(layout.flame_identity(record.item_id).read_text())["scans"]
            items.update({ScanId.parse(scan): fingerprint(record.fingerprint, scan) for scan in scans})
        else:
            reason = record.reason if record.status == SKIPPED else f"flame_fit: {record.reason}"
            skipped.append(ItemRecord(record.item, SKIPPED, reason=reason))
    return items, skipped
