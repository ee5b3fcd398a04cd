"""What is computed from a finished identity training run: the training reconstructions'
figures against their scans (and Global PCA's), previews, and the stage's metrics."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from nphm_core.geometry.surface_metrics import sample_surface, surface_comparison
from nphm_core.models.config import TrainIdentityParams
from nphm_core.models.identity_model import reconstruct, sample_codes
from nphm_core.models.identity_network import IdentityNetwork
from nphm_core.models.pca_models import HeadPCA
from nphm_core.models.registration_regions import outer_faces
from nphm_core.models.train_identity import IdentityData
from nphm_core.models.training import Distributed, TrainingError, TrainingResult
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.scans.canonical import load_canonical_scan
from nphm_core.scans.previews import grid, label, render_mesh, save_png, side_by_side
from nphm_core.scans.scan_io import Scan, load_scan, save_scan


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
