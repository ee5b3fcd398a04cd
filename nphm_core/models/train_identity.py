"""Auto-decoder training of an identity SDF network and per-subject codes (paper sec. 4.1).

Each step draws a batch of subjects; for each, surface points with normals (face and
non-face), near-surface points (surface + N(0, near_std)) and uniform points in the
bounding box. Loss terms (weights from params): |SDF| on the surface, 1 - cos between
the SDF gradient and the scan normal, the eikonal term on all points, exp(-alpha |SDF|)
off the surface, the squared error of the predicted anchors against the subject's
registration, the squared difference of mirror partners' local codes, and the squared
code norm. Every draw is a function of (seed, step, subject), so any number of
processes, and a resumed run, see the same data.
"""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import torch

from nphm_core.core.atomic import write_json
from nphm_core.core.canonical import load_canonical_scan
from nphm_core.core.layout import Layout, ScanId, SubjectId
from nphm_core.core.morphable import Region, template_model
from nphm_core.core.previews import grid, label, render_mesh, save_png, side_by_side
from nphm_core.core.runner import fingerprint
from nphm_core.core.scan_io import Scan, load_scan, save_scan
from nphm_core.geometry.surface_metrics import sample_surface, surface_comparison
from nphm_core.models.anchors import AnchorLayout, choose_anchors
from nphm_core.models.config import IdentityModelParams, TrainIdentityParams
from nphm_core.models.identity_network import IdentityNetwork, sdf_with_gradient
from nphm_core.models.marching import ExtractedMesh, extract_mesh
from nphm_core.models.pca_models import HeadPCA
from nphm_core.models.sample_sdf import SubjectSamples
from nphm_core.models.training import CodeTable, Distributed, Trainer, TrainingError, TrainingResult, load_checkpoint

logger = logging.getLogger(__name__)

BOUNDS_MARGIN = 0.1
"""Margin (NPHM units) around the training surfaces for space points and mesh extraction."""

IDENTITY_TERMS = ("surface", "normals", "eikonal", "off_surface", "anchors", "symmetry", "code")


@dataclasses.dataclass
class IdentityData:
    """What identity training reads: memory-mapped samples and neutral registrations.

    neutral: (S, V, 3) float32 canonical-expression registrations, canonical frame.
    bounds: (2, 3) float32 box around every training surface plus a margin.
    """

    subjects: list[SubjectId]
    samples: list[SubjectSamples]
    neutral: np.ndarray
    bounds: np.ndarray


def load_identity_data(layout: Layout, subjects: list[SubjectId]) -> IdentityData:
    """Open every subject's samples (a missing or corrupt chunk raises, naming the file)."""
    try:
        samples = [SubjectSamples(layout, subject) for subject in subjects]
    except ValueError as error:
        raise TrainingError(str(error)) from None
    neutral = np.stack(
        [
            load_scan(layout.registration(ScanId(s.subject.subject, s.manifest["canonical_expression"]))).vertices
            for s in samples
        ]
    ).astype(np.float32)
    # The first rows are a random subset (rows are shuffled), enough for a bounding box.
    corners = np.concatenate([np.asarray(s.surface[part][:20000, :3]) for s in samples for part in s.surface])
    bounds = np.stack([corners.min(axis=0) - BOUNDS_MARGIN, corners.max(axis=0) + BOUNDS_MARGIN]).astype(np.float32)
    return IdentityData(list(subjects), samples, neutral, bounds)


def registration_regions(layout: Layout, vertex_count: int) -> np.ndarray:
    """(V,) uint8 :class:`Region` of each registration vertex: the template model's labels,
    FACE for the vertices the upsampling added beyond them (they lie on the face)."""
    regions = np.full(vertex_count, Region.FACE, dtype=np.uint8)
    model_regions = template_model(layout).vertex_regions
    if model_regions is not None:
        regions[: len(model_regions)] = model_regions
    return regions


def anchor_regions(layout: Layout, vertex_count: int) -> tuple[np.ndarray, np.ndarray]:
    """(eligible, face): (V,) bool over the registration vertices; anchors sit on the outer
    surface (no mouth or eye interior), denser on the face region."""
    topology = np.load(layout.registration_topology())
    eligible = np.isin(registration_regions(layout, vertex_count), [Region.FACE, Region.HEAD, Region.NECK])
    return eligible, topology["face_mask"] & eligible


def training_anchors(layout: Layout, neutral: np.ndarray, params: IdentityModelParams) -> AnchorLayout:
    """Anchors on the mean of the training subjects' (S, V, 3) neutral registrations."""
    eligible, face = anchor_regions(layout, neutral.shape[1])
    return choose_anchors(
        neutral.mean(axis=0), eligible, params.anchors, params.symmetric, face=face, face_density=params.face_density
    )


@dataclasses.dataclass
class IdentityObjective:
    """Loss terms of one step for this rank's share of the global batch."""

    network: IdentityNetwork
    codes: CodeTable
    data: IdentityData
    anchors: AnchorLayout
    params: TrainIdentityParams
    seed: int
    context: Distributed

    def __post_init__(self) -> None:
        device = self.context.device
        self.anchor_targets = torch.as_tensor(self.data.neutral[:, self.anchors.vertex_ids], device=device)
        self.first, self.second = (index.to(device) for index in self.network.symmetry_pairs())

    def batch_subjects(self, step: int) -> np.ndarray:
        count = len(self.data.subjects)
        rng = np.random.default_rng([self.seed, step])
        return rng.choice(count, size=self.params.batch_subjects, replace=self.params.batch_subjects > count)

    def points(self, step: int, subject: int) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) surface + near + space points of one subject and (n_surface, 3) normals."""
        p = self.params
        rng = np.random.default_rng([self.seed, step, subject])
        samples = self.data.samples[subject]
        surface = np.concatenate(
            [
                samples.surface_points("face", p.face_points, rng),
                samples.surface_points("non_face", p.non_face_points, rng),
            ]
        )
        near = surface[:, :3] + rng.normal(scale=p.near_std, size=(len(surface), 3))
        low, high = self.data.bounds
        space = rng.uniform(low, high, size=(p.space_points, 3))
        return np.concatenate([surface[:, :3], near, space]).astype(np.float32), surface[:, 3:]

    def __call__(self, step: int) -> dict[str, torch.Tensor]:
        device = self.context.device
        subjects = self.context.share(self.batch_subjects(step))
        drawn = [self.points(step, int(s)) for s in subjects]
        points = torch.as_tensor(np.stack([d[0] for d in drawn]), device=device)
        normals = torch.as_tensor(np.stack([d[1] for d in drawn]), device=device, dtype=torch.float32)
        index = torch.as_tensor(subjects, device=device)
        codes = self.codes(index)
        sdf, gradient = sdf_with_gradient(self.network, points, codes, create_graph=True)
        n_surface = normals.shape[1]
        space = sdf[:, 2 * n_surface :]
        terms = {
            "surface": sdf[:, :n_surface].abs().mean(),
            "normals": (1.0 - torch.nn.functional.cosine_similarity(gradient[:, :n_surface], normals, dim=-1)).mean(),
            "eikonal": ((gradient.norm(dim=-1) - 1.0) ** 2).mean(),
            "off_surface": torch.exp(-self.params.off_surface_alpha * space.abs()).mean(),
            "code": (codes**2).sum(dim=-1).mean(),
        }
        zero = sdf.new_zeros(())
        if self.anchors.count:
            predicted = self.network.anchor_positions(codes)
            terms["anchors"] = ((predicted - self.anchor_targets[index]) ** 2).sum(dim=-1).mean()
        else:
            terms["anchors"] = zero
        if len(self.first):
            _, local, _ = self.network.split_code(codes)
            terms["symmetry"] = ((local[:, self.first] - local[:, self.second]) ** 2).sum(dim=-1).mean()
        else:
            terms["symmetry"] = zero
        return terms


def build_network(
    params: IdentityModelParams, anchors: AnchorLayout, mean_anchors: np.ndarray, seed: int
) -> IdentityNetwork:
    torch.manual_seed(seed)
    return IdentityNetwork(params, anchors, mean_anchors)


def train_identity_model(
    layout: Layout,
    model: str,
    model_params: IdentityModelParams,
    params: TrainIdentityParams,
    seed: int,
    context: Distributed,
    subjects: list[SubjectId],
    run_fingerprint: str,
    on_step=None,
) -> tuple[IdentityNetwork, CodeTable, IdentityData, TrainingResult]:
    """Train (or resume) the identity network of ``model`` on ``subjects``; writes the
    checkpoint, the anchor layout, the model description and the DVCLive log."""
    data = load_identity_data(layout, subjects)
    anchors = training_anchors(layout, data.neutral, model_params)
    mean_anchors = data.neutral[:, anchors.vertex_ids].mean(axis=0)
    network = build_network(model_params, anchors, mean_anchors, seed).to(context.device)
    generator = torch.Generator().manual_seed(seed)
    codes = CodeTable(len(subjects), network.code_dim, params.optimiser.code_init_std, generator).to(context.device)
    weights = params.weights.model_dump()
    trainer = Trainer(
        network,
        codes,
        {name: weights[name] for name in IDENTITY_TERMS},
        params.optimiser,
        layout.checkpoint("identity", model),
        layout.training_log_dir("identity", model),
        run_fingerprint,
        context,
    )
    objective = IdentityObjective(network, codes, data, anchors, params, seed, context)
    result = trainer.run(objective, on_step)
    if context.is_main:
        anchors.save(layout.anchor_layout(model))
        write_json(
            layout.model_description("identity", model),
            {
                "subjects": [str(s) for s in subjects],
                "network": model_params.model_dump(mode="json"),
                "anchors": model_params.anchors,
                "symmetric": model_params.symmetric,
                "bounds": data.bounds.tolist(),
                "steps": result.steps,
            },
        )
    return network, codes, data, result


@dataclasses.dataclass
class IdentityModel:
    """A trained identity model, loaded for the stages downstream."""

    network: IdentityNetwork
    codes: torch.Tensor  # (S, D) training codes
    subjects: list[str]
    bounds: np.ndarray  # (2, 3)
    fingerprint: str  # of the training run that wrote the checkpoint, and its step


def load_identity_model(layout: Layout, model: str, device: torch.device | str = "cpu") -> IdentityModel:
    """The trained network and codes of ``model`` (a missing artifact raises, naming it)."""
    description_path = layout.model_description("identity", model)
    try:
        description = json.loads(description_path.read_text())
        anchors = AnchorLayout.load(layout.anchor_layout(model))
    except (OSError, ValueError) as error:
        raise TrainingError(
            f"{description_path}: identity model of '{model}' missing or unreadable ({error})"
        ) from None
    state = load_checkpoint(layout.checkpoint("identity", model), device)
    config = IdentityModelParams.model_validate(description["network"])
    network = IdentityNetwork(config, anchors, np.zeros((anchors.count, 3), np.float32))
    network.load_state_dict(state["network"])
    network.to(device).eval()
    codes = state["codes"]["embedding.weight"].to(device)
    return IdentityModel(
        network,
        codes,
        description["subjects"],
        np.asarray(description["bounds"], dtype=np.float32),
        fingerprint(state["fingerprint"], int(state["step"])),
    )


def batched_field(field, device: torch.device, batch: int = 65536):
    """A numpy SDF ``(N, 3) -> (N,)`` from a torch one ``(1, n, 3) -> (1, n)``, evaluated
    ``batch`` points at a time without gradients, for marching cubes."""

    def evaluate(points: np.ndarray) -> np.ndarray:
        out = []
        with torch.no_grad():
            for start in range(0, len(points), batch):
                chunk = torch.as_tensor(points[start : start + batch], device=device, dtype=torch.float32)
                out.append(field(chunk[None])[0].cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0, np.float32)

    return evaluate


def sdf_function(network: IdentityNetwork, code: torch.Tensor, batch: int = 65536):
    """A numpy SDF ``(N, 3) -> (N,)`` of one identity code, for marching cubes."""
    return batched_field(lambda points: network(points, code[None]), code.device, batch)


def reconstruct(network: IdentityNetwork, code: torch.Tensor, bounds: np.ndarray, resolution: int) -> ExtractedMesh:
    """Marching-cubes mesh of one code's SDF (coarse to fine), canonical frame."""
    return extract_mesh(
        sdf_function(network, code),
        bounds[0],
        bounds[1],
        resolution,
        coarse_resolution=mesh_coarse_resolution(resolution),
    )


def mesh_coarse_resolution(resolution: int, minimum: int = 17) -> int:
    """The coarsest lattice ``(resolution - 1) / 2**k + 1`` of at least ``minimum`` points."""
    coarse = resolution
    while (coarse - 1) % 2 == 0 and (coarse - 1) // 2 + 1 >= minimum:
        coarse = (coarse - 1) // 2 + 1
    return coarse


def outer_faces(layout: Layout, faces: np.ndarray) -> np.ndarray:
    """(F,) bool: registration triangles on the outer surface (not the mouth interior,
    which no scanner sees), the part of a mesh baseline that metrics sample."""
    regions = registration_regions(layout, int(faces.max()) + 1)
    visible = np.isin(regions, [Region.FACE, Region.HEAD, Region.NECK, Region.EYE])
    return visible[faces].all(axis=1)


@dataclasses.dataclass(frozen=True)
class TrainedIdentity:
    """A finished identity training run, for what is computed from it afterwards.

    Attributes:
        layout: artifact layout.
        model: ``nphm`` or ``npm``.
        network: the trained network (left in eval mode by the readers).
        codes: (S, D) float32 training codes, detached.
        data: the training subjects' samples and registrations.
        params: the ``train_identity`` section.
        seed: ``base.seed``.
    """

    layout: Layout
    model: str
    network: IdentityNetwork
    codes: torch.Tensor
    data: IdentityData
    params: TrainIdentityParams
    seed: int


def training_reconstruction_metrics(trained: TrainedIdentity) -> dict:
    """Chamfer etc. of every training identity's reconstruction, and of its Global PCA
    reconstruction (the neutral registration projected on the PCA), against its scan."""
    layout, model, network, codes = trained.layout, trained.model, trained.network, trained.codes
    data, params, seed = trained.data, trained.params, trained.seed
    topology = np.load(layout.registration_topology())
    faces, face_mask = topology["faces"], topology["face_mask"]
    pca = HeadPCA.load(layout.pca_model("global_pca"))
    visible = outer_faces(layout, faces)
    per_subject, evaluations = [], []
    network.eval()
    for index, (subject, samples) in enumerate(zip(data.subjects, data.samples)):
        rng = np.random.default_rng([seed, index])
        scan = load_canonical_scan(layout, ScanId(subject.subject, samples.manifest["canonical_expression"]))
        truth = sample_surface(scan.vertices, scan.faces, params.metric_points, rng)
        registration = data.neutral[index].astype(np.float64)
        mesh = reconstruct(network, codes[index], data.bounds, params.mesh_resolution)
        if len(mesh.faces) == 0:
            raise TrainingError(f"{subject.subject}: reconstruction is empty (no zero level set in the bounding box)")
        save_scan(layout.reconstruction(model, subject), Scan(vertices=mesh.vertices, faces=mesh.faces))
        evaluations.append(mesh.evaluations / params.mesh_resolution**3)
        pca_vertices = pca.identity.reconstruct(pca.identity.project(registration)).astype(np.float64)
        per_subject.append(
            {
                model: surface_comparison(
                    mesh.vertices, mesh.faces, truth, registration, face_mask, params.metric_points, rng
                ),
                "global_pca": surface_comparison(
                    pca_vertices, faces, truth, registration, face_mask, params.metric_points, rng, visible
                ),
            }
        )
    summary = {}
    for method in (model, "global_pca"):
        summary[method] = {
            region: {
                key: float(np.mean([s[method][region][key] for s in per_subject]))
                for key in per_subject[0][method][region]
            }
            for region in ("head", "face")
        }
    summary["mesh_evaluations_share"] = float(np.mean(evaluations))
    return summary


def sample_codes(codes: torch.Tensor, count: int, seed: int) -> torch.Tensor:
    """(count, D) codes from a diagonal Gaussian fitted to the training codes."""
    generator = torch.Generator().manual_seed(seed)
    mean, std = codes.mean(dim=0), codes.std(dim=0) if len(codes) > 1 else torch.zeros_like(codes[0])
    noise = torch.randn((count, codes.shape[1]), generator=generator).to(codes.device)
    return mean + noise * std


def write_previews(trained: TrainedIdentity) -> None:
    """Renders of the first training reconstructions next to their scans, and of identities
    drawn from a Gaussian fitted to the training codes."""
    layout, model, network, codes = trained.layout, trained.model, trained.network, trained.codes
    data, params, seed = trained.data, trained.params, trained.seed
    if params.previews == 0:
        return
    pairs = []
    for subject, samples in list(zip(data.subjects, data.samples))[: params.previews]:
        mesh = load_scan(layout.reconstruction(model, subject))
        scan = load_canonical_scan(layout, ScanId(subject.subject, samples.manifest["canonical_expression"]))
        pairs.append(
            side_by_side(
                render_mesh(mesh.vertices, mesh.faces),
                render_mesh(scan.vertices, scan.faces),
                labels=[f"{subject.subject} {model}", f"{subject.subject} scan"],
            )
        )
    save_png(layout.training_preview(model, "reconstructions"), grid(pairs, 2))
    drawn = sample_codes(codes, params.previews, seed)
    meshes = [reconstruct(network, code, data.bounds, params.mesh_resolution) for code in drawn]
    renders = [label(render_mesh(m.vertices, m.faces), f"random {model} {i + 1}") for i, m in enumerate(meshes)]
    save_png(layout.training_preview(model, "samples"), grid(renders, 4))


def identity_training_metrics(trained: TrainedIdentity, result: TrainingResult, distributed: Distributed) -> dict:
    """``metrics/train_identity(_npm).json``: the run (steps, processes, device, final loss
    terms, points per second of this session's steps) and the training reconstructions'
    figures (:func:`training_reconstruction_metrics`)."""
    params = trained.params
    points_per_step = params.batch_subjects * (2 * (params.face_points + params.non_face_points) + params.space_points)
    steps_run = result.steps - result.resumed_from
    metrics = {
        "model": trained.model,
        "subjects": len(trained.data.subjects),
        "steps": result.steps,
        "processes": distributed.world_size,
        "device": str(distributed.device),
        "final_loss": result.final_terms,
        "points_per_second": points_per_step * steps_run / result.seconds if steps_run and result.seconds else None,
    }
    metrics.update(training_reconstruction_metrics(trained))
    return metrics
