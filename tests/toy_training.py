"""A toy training set for the training tests: subjects that are spheres of different radii.

Writes, under a project root, what the training stages read: the registration topology,
each subject's registrations (an icosphere; the posed one moves its face region, by
FACE_SHIFT) and aligned scans (the registrations themselves), then runs the real ``sample_sdf`` step on them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import trimesh

from nphm_core.geometry.similarity import Similarity
from nphm_core.models.anchors import choose_anchors
from nphm_core.models.config import IdentityModelParams, OptimiserParams, SampleSdfParams, TrainIdentityParams
from nphm_core.models.identity_network import IdentityNetwork
from nphm_core.models.sample_sdf import SampleSdfStep
from nphm_core.models.train_identity import IdentityData, IdentityObjective, load_identity_data
from nphm_core.models.training import CodeTable, Distributed, Trainer
from nphm_core.pipeline.atomic import write_json, write_npz
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.scans.scan_io import Scan, save_scan

RADII = (0.30, 0.34, 0.38, 0.42)
EXPRESSIONS = ("neutral_open", "smile")
FACE_SHIFT = np.array([0.0, -0.02, 0.01])
"""Translation of the face region of each posed registration, NPHM units."""
SMALL_NETWORK = IdentityModelParams(
    global_dim=8,
    local_dim=4,
    hidden=16,
    layers=3,
    skip_layer=1,
    pos_hidden=16,
    init_radius=0.35,
    init_centre=(0.0, 0.0, 0.0),
)


def sphere_project(root: Path, radii=RADII) -> tuple[Layout, list[SubjectId]]:
    layout = Layout(root)
    sphere = trimesh.creation.icosphere(subdivisions=3)
    faces = np.asarray(sphere.faces, dtype=np.int64)
    unit = np.asarray(sphere.vertices)
    face_mask = unit[:, 2] > 0.3
    write_npz(layout.registration_topology(), faces=faces, face_mask=face_mask)
    subjects = []
    for index, radius in enumerate(radii):
        subject = SubjectId(f"{index:03d}")
        subjects.append(subject)
        neutral = unit * radius
        posed = neutral + face_mask[:, None] * FACE_SHIFT
        for expression, vertices in zip(EXPRESSIONS, (neutral, posed)):
            scan_id = ScanId(subject.subject, expression)
            save_scan(layout.registration(scan_id), Scan(vertices=vertices, faces=faces))
            save_scan(layout.scan_mesh(scan_id), Scan(vertices=vertices, faces=faces))
            write_json(layout.canonical_transform(scan_id), Similarity(1.0, np.eye(3), np.zeros(3)).to_json())
    params = SampleSdfParams(
        face_points=2000, non_face_points=1000, pairs_per_scan=1000, face_distance_mm=20.0,
        posed_face_points=2000, posed_non_face_points=1000,
    )  # fmt: skip
    step = SampleSdfStep(layout, params, 0, {s.subject: EXPRESSIONS for s in subjects}, {s.subject: EXPRESSIONS[0] for s in subjects})
    for subject in subjects:
        step(subject)
    return layout, subjects


def identity_trainer(
    layout: Layout,
    subjects: list[SubjectId],
    work: Path,
    steps: int,
    context: Distributed | None = None,
    batch: int = 2,
    checkpoint_every: int = 4,
    anchors: int = 12,
    halve_every: int = 1000,
) -> tuple[Trainer, IdentityObjective, IdentityData]:
    """A small identity network, codes, trainer and objective on the sphere subjects."""
    context = context or Distributed(0, 1, torch.device("cpu"))
    data = load_identity_data(layout, subjects)
    mean = data.neutral.mean(axis=0)
    layout_anchors = choose_anchors(
        mean, np.ones(len(mean), bool), anchors, True, face=np.load(layout.registration_topology())["face_mask"]
    )
    torch.manual_seed(0)
    network = IdentityNetwork(SMALL_NETWORK, layout_anchors, data.neutral[:, layout_anchors.vertex_ids].mean(axis=0))
    params = TrainIdentityParams(
        optimiser=OptimiserParams(
            steps=steps,
            checkpoint_every=checkpoint_every,
            log_every=1,
            learning_rate=2e-3,
            code_learning_rate=2e-3,
            halve_every=halve_every,
        ),
        batch_subjects=batch,
        face_points=64,
        non_face_points=32,
        space_points=32,
    )
    codes = CodeTable(len(subjects), network.code_dim, params.optimiser.code_init_std, torch.Generator().manual_seed(0))
    weights = params.weights.model_dump()
    trainer = Trainer(
        network, codes, weights, params.optimiser, work / "checkpoint.pt", work / "dvclive", "toy", context
    )
    return trainer, IdentityObjective(network, codes, data, layout_anchors, params, 0, context), data
