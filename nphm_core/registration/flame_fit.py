"""Fit a FLAME-format model jointly to all expression scans of one subject (paper sec. 3.2).

Shared across the subject: an identity code (truncated to ``shape_components``, fewer than
generated the data) and a scale. Per scan: expression weights, jaw pose and a rotation and
translation correction on top of ``rigid_align``. Loss: landmark L1 + a robust
point-to-plane distance from model face vertices to their nearest scan points (pairs
farther than a cut-off are ignored) + regularisers; a rigid warm-up on landmarks first.

Frames and units: scans and landmarks arrive in the canonical NPHM frame; the model is in
FLAME metres, placed by ``x = 4 s (R v + t)``; losses are computed in millimetres.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import zlib
from collections import defaultdict

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from nphm_core.frontend.steps import load_aligned_scan, read_lifted, read_transform, read_view
from nphm_core.geometry.normals import vertex_normals
from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.geometry.similarity import Similarity
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT, NPHM_UNITS_PER_METRE
from nphm_core.pipeline.atomic import atomic_path, write_json
from nphm_core.pipeline.errors import ScanError
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.pipeline.runner import ItemRecord, fingerprint, upstream_items
from nphm_core.pipeline.threads import pin_threads
from nphm_core.registration.config import FlameFitParams
from nphm_core.registration.flame_layer import FlameLayer, batch_rodrigues
from nphm_core.registration.hair import hair_mask_2d, vertices_under_mask
from nphm_core.scans.morphable import (
    JOINT_NAMES,
    LANDMARKS_USED,
    MorphableModel,
    Region,
    template_model,
)
from nphm_core.scans.previews import colour_bar, distance_colours, save_png, side_by_side
from nphm_core.scans.render import RenderParams, frontal_camera, render_scan
from nphm_core.scans.scan_io import Scan, save_scan

logger = logging.getLogger(__name__)

JAW = JOINT_NAMES.index("jaw")
EXPLODED = 1000.0
"""A full-fit loss this many times its first value means the fit ran away."""


@dataclasses.dataclass
class ScanTarget:
    """One scan to fit, canonical frame.

    points: (N, 3) float64 scan points; normals: (N, 3) unit normals;
    landmarks: (68, 3) back-projected landmarks, NaN where dropped.
    """

    points: np.ndarray
    normals: np.ndarray
    landmarks: np.ndarray


@dataclasses.dataclass
class SubjectFit:
    """The fit of one subject's T scans.

    shape: (S,) identity; scale: shared; expression: (T, E); jaw: (T, 3) axis-angle;
    rotation: (T, 3) axis-angle and translation: (T, 3) mm corrections;
    vertices: (T, V, 3) float64 fitted meshes, canonical frame; losses: final terms.
    """

    shape: np.ndarray
    scale: float
    expression: np.ndarray
    jaw: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    vertices: np.ndarray
    losses: dict[str, float]


class _Parameters(torch.nn.Module):
    def __init__(self, scans: int, num_shape: int, num_expression: int) -> None:
        super().__init__()
        self.shape = torch.nn.Parameter(torch.zeros(1, num_shape))
        self.log_scale = torch.nn.Parameter(torch.zeros(1))
        self.expression = torch.nn.Parameter(torch.zeros(scans, num_expression))
        self.jaw = torch.nn.Parameter(torch.zeros(scans, 3))
        self.rotation = torch.nn.Parameter(torch.zeros(scans, 3))
        self.translation_mm = torch.nn.Parameter(torch.zeros(scans, 3))


def _place(layer: FlameLayer, p: _Parameters) -> torch.Tensor:
    """(T, V, 3) model vertices in the canonical frame, mm."""
    scans = p.expression.shape[0]
    pose = torch.zeros(scans, 3 * layer.num_joints)
    pose = torch.cat([pose[:, : 3 * JAW], p.jaw, pose[:, 3 * JAW + 3 :]], dim=1)
    vertices = layer(p.shape.expand(scans, -1), p.expression, pose)
    rotated = torch.einsum("tij,tvj->tvi", batch_rodrigues(p.rotation), vertices)
    canonical_metres = torch.exp(p.log_scale) * (rotated + p.translation_mm[:, None, :] / 1000.0)
    return canonical_metres * NPHM_UNITS_PER_METRE * MM_PER_CANONICAL_UNIT


def fit_subject(model: MorphableModel, scans: list[ScanTarget], face_vertex_ids: np.ndarray, params: FlameFitParams) -> SubjectFit:
    """Fit ``model`` to a subject's scans (see the module docstring).

    Args:
        model: the FLAME-format model (its first ``params.shape_components`` identity
            components are used).
        scans: the subject's scans, canonical frame.
        face_vertex_ids: model vertices whose distance to the scan enters the data term.
        params: weights, iterations, cut-off.

    Raises:
        ScanError: the fit diverged (non-finite loss, or landmark error beyond the limit).
    """
    layer = FlameLayer(model, num_shape=min(params.shape_components, model.num_shape), vertex_ids=face_vertex_ids)
    data_rows = torch.as_tensor(np.searchsorted(layer.vertex_ids, face_vertex_ids))
    p = _Parameters(len(scans), layer.num_shape, layer.num_expression)
    targets = [_prepare(scan) for scan in scans]
    lmk_target = torch.as_tensor(np.stack([t["landmarks"] for t in targets]), dtype=torch.float32)
    lmk_valid = torch.isfinite(lmk_target).all(-1)
    lmk_valid[:, [i for i in range(68) if i not in set(LANDMARKS_USED.tolist())]] = False
    lmk_target = torch.nan_to_num(lmk_target)

    def landmark_loss(vertices: torch.Tensor) -> torch.Tensor:
        error = (layer.landmarks(vertices) - lmk_target).abs().sum(-1)
        return (error * lmk_valid).sum() / lmk_valid.sum().clamp(min=1)

    rigid = torch.optim.Adam([p.log_scale, p.rotation, p.translation_mm], lr=params.learning_rate)
    for _ in range(params.rigid_iterations):
        rigid.zero_grad()
        loss = landmark_loss(_place(layer, p))
        loss.backward()
        rigid.step()

    optimiser = torch.optim.Adam(p.parameters(), lr=params.learning_rate)
    pairs = None
    terms: dict[str, torch.Tensor] = {}
    for iteration in range(params.iterations):
        optimiser.zero_grad()
        vertices = _place(layer, p)
        # Coarse to fine: a wide robust scale and cut-off first, the configured ones at the end.
        widen = params.anneal ** (1.0 - iteration / max(params.iterations - 1, 1))
        if iteration % params.correspondence_every == 0:
            pairs = _correspondences(vertices[:, data_rows].detach().numpy(), targets, params.cutoff_mm * widen)
        terms = {
            "landmark": params.landmark_weight * landmark_loss(vertices),
            "point_to_plane": params.data_weight * _point_to_plane(vertices[:, data_rows], pairs, params.robust_mm * widen),
            "shape_reg": params.shape_regularisation * (p.shape**2).sum(),
            "expression_reg": params.expression_regularisation * (p.expression**2).sum() / len(scans),
            "jaw_reg": params.jaw_regularisation * (p.jaw**2).sum() / len(scans),
        }
        loss = sum(terms.values())
        if iteration == 0:
            first_loss = loss.item()
        if not torch.isfinite(loss) or loss.item() > EXPLODED * max(first_loss, 1e-6):
            raise ScanError(f"fit diverged at iteration {iteration}: loss {loss.item():.4g} (started at {first_loss:.4g})")
        loss.backward()
        optimiser.step()

    with torch.no_grad():
        full = FlameLayer(model, num_shape=layer.num_shape)
        placed = _place(full, p).double().numpy() / MM_PER_CANONICAL_UNIT
        landmark_error = landmark_loss(_place(layer, p)).item()
    if landmark_error > params.max_landmark_error_mm:
        raise ScanError(f"fit diverged: mean landmark L1 error {landmark_error:.1f} mm > {params.max_landmark_error_mm} mm")
    return SubjectFit(
        shape=p.shape.detach().numpy()[0].astype(np.float64),
        scale=float(torch.exp(p.log_scale).item()),
        expression=p.expression.detach().numpy().astype(np.float64),
        jaw=p.jaw.detach().numpy().astype(np.float64),
        rotation=p.rotation.detach().numpy().astype(np.float64),
        translation=p.translation_mm.detach().numpy().astype(np.float64),
        vertices=placed,
        losses={name: float(value.item()) for name, value in terms.items()},
    )


def frame_correction(fit: SubjectFit, index: int) -> Similarity:
    """The rigid map from the frame the fit ran in (rigid_align's) to the fitted model's own
    frame for scan ``index``: the fit places the model at x = 4 s (R v + t), so
    R^T (x - 4 s t) = 4 s v puts the scan where the model's unturned head is (the subject's
    scale s kept). Canonical NPHM units in and out."""
    rotation = Rotation.from_rotvec(fit.rotation[index]).as_matrix()
    shift = NPHM_UNITS_PER_METRE * fit.scale * fit.translation[index] / 1000.0
    return Similarity(1.0, rotation.T, -rotation.T @ shift)


def _prepare(scan: ScanTarget) -> dict:
    points_mm = scan.points * MM_PER_CANONICAL_UNIT
    return {
        "tree": cKDTree(points_mm),
        "points": points_mm,
        "normals": scan.normals,
        "landmarks": scan.landmarks * MM_PER_CANONICAL_UNIT,
    }


def _correspondences(vertices_mm: np.ndarray, targets: list[dict], cutoff_mm: float) -> dict[str, torch.Tensor]:
    """Nearest scan point and normal per model vertex, and which pairs are within the cut-off."""
    points, normals, valid = [], [], []
    for vertices, target in zip(vertices_mm, targets):
        distance, index = target["tree"].query(vertices, workers=-1)
        points.append(target["points"][index])
        normals.append(target["normals"][index])
        valid.append(distance < cutoff_mm)
    as_float = lambda arrays: torch.as_tensor(np.stack(arrays), dtype=torch.float32)  # noqa: E731
    return {"points": as_float(points), "normals": as_float(normals), "valid": torch.as_tensor(np.stack(valid))}


def _point_to_plane(vertices: torch.Tensor, pairs: dict[str, torch.Tensor], robust_mm: float) -> torch.Tensor:
    """Mean Geman-McClure point-to-plane distance (mm) over pairs within the cut-off."""
    distance = ((vertices - pairs["points"]) * pairs["normals"]).sum(-1)
    robust = distance**2 / (distance**2 + robust_mm**2) * robust_mm
    return (robust * pairs["valid"]).sum() / pairs["valid"].sum().clamp(min=1)


def scan_target(
    layout: Layout, scan_id: ScanId, scan: Scan, transform: Similarity, count: int, rng: np.random.Generator
) -> ScanTarget:
    """``count`` random points of ``scan`` (the raw scan moved by ``transform``: rigid_align's
    frame or the canonical one) away from hair (``flame_fit``'s mask, where there is one),
    and its back-projected landmarks moved by the same transform."""
    normals = vertex_normals(scan.vertices, scan.faces)
    keep = np.ones(len(scan.vertices), dtype=bool)
    if layout.hair_mask(scan_id).exists():
        keep &= ~np.load(layout.hair_mask(scan_id))
    candidates = np.flatnonzero(keep)
    chosen = rng.choice(candidates, size=min(count, len(candidates)), replace=False)
    lifted, _ = read_lifted(layout, scan_id)
    return ScanTarget(scan.vertices[chosen], normals[chosen], transform.apply(lifted))


def write_hair_mask(layout: Layout, scan_id: ScanId, canonical_vertices: np.ndarray, max_distance: float) -> float:
    """Segment hair and non-skin on the landmarks' view, carry it onto the scan's vertices
    (given in the canonical frame) and save it; returns the masked fraction of vertices.
    Needs MediaPipe's 478 points. A view without the scan's colours (the landmarks were
    found on a colourless retry: the colours are missing or false) masks nothing.
    """
    points = np.asarray(json.loads(layout.landmarks_2d(scan_id).read_text())["raw_px"], dtype=np.float64)
    if len(points) < 468:
        raise ScanError(f"{layout.landmarks_2d(scan_id)}: the colour hair mask needs MediaPipe's face mesh (landmarks.detector: mediapipe)")
    view = read_view(layout, scan_id)
    if not view.colours:
        under = np.zeros(len(canonical_vertices), dtype=bool)
    else:
        mask = hair_mask_2d(view.rgb, view.depth, points, max_distance)
        transform = read_transform(layout, scan_id)
        raw = (canonical_vertices - transform.translation) @ transform.rotation / transform.scale
        mm_per_unit = transform.scale * MM_PER_CANONICAL_UNIT
        under = vertices_under_mask(raw, view.camera, view.depth, mask, tolerance=HAIR_DEPTH_TOLERANCE_MM / mm_per_unit)
    with atomic_path(layout.hair_mask(scan_id)) as tmp:
        np.save(tmp, under)
    return float(under.mean())


HAIR_DEPTH_TOLERANCE_MM = 2.0
"""A vertex takes its pixel's hair label when it lies this close to the rendered depth."""


@dataclasses.dataclass(frozen=True)
class FlameFitStep:
    """Picklable per-subject work of the ``flame_fit`` stage."""

    layout: Layout
    params: FlameFitParams
    expressions: dict[str, tuple[str, ...]]  # subject -> its scans that reached rigid_align
    seed: int
    threads: int = 1

    def __call__(self, subject: SubjectId) -> dict:
        pin_threads(self.threads)
        model = template_model(self.layout)
        scan_ids = [ScanId(subject.subject, expression) for expression in self.expressions[subject.subject]]
        scans = [load_aligned_scan(self.layout, scan_id) for scan_id in scan_ids]
        hair = {}
        for scan_id, scan in zip(scan_ids, scans):
            if self.params.hair_mask == "colour":
                hair[str(scan_id)] = write_hair_mask(self.layout, scan_id, scan.vertices, self.params.hair_colour_distance)
            else:
                self.layout.hair_mask(scan_id).unlink(missing_ok=True)
        rng = np.random.default_rng([self.seed, zlib.crc32(subject.subject.encode())])
        rigid = [read_transform(self.layout, scan_id) for scan_id in scan_ids]
        targets = [
            scan_target(self.layout, scan_id, scan, transform, self.params.scan_points, rng)
            for scan_id, scan, transform in zip(scan_ids, scans, rigid)
        ]
        face = np.flatnonzero(model.vertex_regions == Region.FACE)
        try:
            fit = fit_subject(model, targets, face, self.params)
        except ScanError as error:
            raise ScanError(f"subject {subject}: {error}") from None
        for index, scan_id in enumerate(scan_ids):
            correction = frame_correction(fit, index)
            canonical = rigid[index].then(correction)
            write_json(
                self.layout.canonical_transform(scan_id),
                {
                    "maps": "raw scan -> NPHM canonical frame: x' = s R x + t (rigid_align's, refined by the fit)",
                    **canonical.to_json(),
                },
            )
            fitted = correction.apply(fit.vertices[index])
            save_scan(self.layout.flame_mesh(scan_id), Scan(vertices=fitted, faces=model.faces))
            write_json(
                self.layout.flame_scan_params(scan_id),
                {
                    "expression": fit.expression[index],
                    "expression_names": model.expression_names[: fit.expression.shape[1]],
                    "jaw_axis_angle": fit.jaw[index],
                    "rotation_correction_axis_angle": fit.rotation[index],
                    "translation_correction_mm": fit.translation[index],
                },
            )
            scan = Scan(vertices=correction.apply(scans[index].vertices), faces=scans[index].faces, vertex_colors=scans[index].vertex_colors)
            save_png(self.layout.preview("flame_fit", scan_id), distance_preview(scan, fitted, model.faces))
        write_json(
            self.layout.flame_identity(subject),
            {"shape": fit.shape, "scale": fit.scale, "scans": [str(s) for s in scan_ids], "losses": fit.losses},
        )
        masked = float(np.mean(list(hair.values()))) if hair else 0.0
        return {"scans": len(scan_ids), "scale": fit.scale, "hair_masked_fraction": masked, **fit.losses}


def distance_preview(scan: Scan, fitted: np.ndarray, faces: np.ndarray, max_mm: float = 3.0) -> np.ndarray:
    """Scan and fitted mesh side by side (frontal, canonical frame); the fitted mesh is
    coloured by its distance to the scan, blue 0 to red ``max_mm``."""
    camera = frontal_camera(scan.vertices, RenderParams(width=400, height=400))
    left = render_scan(scan, camera, shading=0.6, key_light_deg=0.0).rgb
    _, distance, _ = closest_points(MeshRaycaster(scan.vertices, scan.faces), fitted)
    colours = distance_colours(distance * MM_PER_CANONICAL_UNIT, max_mm)
    right = render_scan(Scan(vertices=fitted, faces=faces, vertex_colors=colours), camera, shading=0.5, key_light_deg=0.0).rgb
    return side_by_side(left, right, colour_bar(camera.height, max_mm), labels=["scan", "fit: distance to the scan", ""])


def subject_items(layout: Layout) -> tuple[dict[SubjectId, str], list[ItemRecord], dict[str, tuple[str, ...]]]:
    """The subjects to fit, each on the scans that reached ``rigid_align`` (with one
    fingerprint of their results), skip records for the scans that did not, and each
    subject's expressions."""
    ready, skipped = upstream_items(layout, "rigid_align")
    expressions, upstream = defaultdict(list), defaultdict(list)
    for scan_id, scan_fingerprint in sorted(ready.items()):
        expressions[scan_id.subject].append(scan_id.expression)
        upstream[scan_id.subject].append(scan_fingerprint)
    items = {SubjectId(subject): fingerprint(upstream[subject]) for subject in expressions}
    return items, skipped, {subject: tuple(names) for subject, names in expressions.items()}
