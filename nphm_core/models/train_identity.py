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
import logging

import numpy as np
import torch

from nphm_core.models.anchors import AnchorLayout, choose_anchors
from nphm_core.models.config import IdentityModelParams, TrainIdentityParams
from nphm_core.models.identity_network import IdentityNetwork, sdf_with_gradient
from nphm_core.models.registration_regions import anchor_regions
from nphm_core.models.sample_sdf import SubjectSamples
from nphm_core.models.training import CodeTable, Distributed, Trainer, TrainingError, TrainingResult
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.scans.scan_io import load_scan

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


