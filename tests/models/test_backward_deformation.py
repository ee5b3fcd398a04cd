"""The ImFace-style baseline: a backward deformation trained on the toy spheres recovers
their known face shift, and its fit recovers a training scan's code from that scan's samples.

The identity is an exact sphere SDF (radius = the subject's one-number code), so what is
measured is the deformation alone: each posed toy scan is its sphere with the face cap
moved by ``FACE_SHIFT``, so the backward map must carry posed cap points by -FACE_SHIFT
and leave the rest of the sphere where it is.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from toy_training import EXPRESSIONS, FACE_SHIFT, RADII, sphere_project

from nphm_core.evaluation.config import EvaluateFitParams
from nphm_core.evaluation.fit_neural import fit_backward_expression
from nphm_core.models.backward_deformation import posed_sdf, reconstruct_posed
from nphm_core.models.config import ExpressionModelParams, OptimiserParams, TrainExpressionParams
from nphm_core.models.expression_network import ExpressionNetwork
from nphm_core.models.sample_sdf import SubjectSamples
from nphm_core.models.train_expression import BackwardObjective, ExpressionData, held_back_error_mm
from nphm_core.models.training import CodeTable, Distributed, Trainer

TRAINING_STEPS = 400


class SphereIdentity(torch.nn.Module):
    """Exact SDF of spheres about the origin; a subject's code is its radius."""

    code_dim = 1

    def forward(self, points: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        return points.norm(dim=-1) - codes[:, None, 0]

    def identity_features(self, codes: torch.Tensor) -> torch.Tensor:
        return codes


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(backward network, (E, d) codes, data, sphere identity, (S, 1) radii) after training."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("backward_spheres")
    layout, subjects = sphere_project(root)
    samples = [SubjectSamples(layout, subject) for subject in subjects]
    scans = [(s, e) for s in range(len(subjects)) for e in range(len(EXPRESSIONS))]
    data = ExpressionData(samples, scans, [f"{subjects[s]}/{EXPRESSIONS[e]}" for s, e in scans])
    radii = torch.tensor(RADII, dtype=torch.float32)[:, None]
    context = Distributed(0, 1, torch.device("cpu"))
    params = TrainExpressionParams(
        optimiser=OptimiserParams(
            steps=TRAINING_STEPS, learning_rate=2e-3, code_learning_rate=5e-3, halve_every=300, checkpoint_every=1000
        ),
        batch_scans=4,
        pairs=200,
        backward={"surface_points": 200, "surface_weight": 1.0},
    )
    torch.manual_seed(0)
    network = ExpressionNetwork(ExpressionModelParams(expression_dim=4, identity_dim=2, hidden=32, layers=3, skip_layer=2), 1)
    codes = CodeTable(len(scans), 4, 0.1, torch.Generator().manual_seed(0))
    identity = SphereIdentity()
    objective = BackwardObjective(network, codes, radii, data, params, 0, context, identity, radii)
    weights = {"correspondence": params.correspondence_weight, "surface": 1.0, "code": params.code_weight}
    trainer = Trainer(network, codes, weights, params.optimiser, root / "checkpoint.pt", root / "live", "toy", context)
    result = trainer.run(objective)
    yield network.eval(), codes.weight.detach().clone(), data, identity, radii, result
    torch.set_num_threads(threads)


def test_backward_training_recovers_the_known_face_shift(trained):
    """Measured: held-back pairs 0.28 mm mean (2.89 mm after one step); the posed surface
    points' |SDF| 0.05-0.14 mm per scan."""
    network, codes, data, identity, radii, result = trained
    assert set(result.final_terms) == {"correspondence", "surface", "code", "total"}
    # Held-back pairs carried from posed to neutral: the face cap moves back by FACE_SHIFT.
    error = held_back_error_mm(network, codes, radii, data, backward=True)
    assert error["held_back_error_mm_mean"] < 0.5, error
    # The posed scans' surface points land on the sphere.
    for scan, (subject, block) in enumerate(data.scans):
        points = torch.as_tensor(np.array(data.samples[subject].posed[block][:500, :3]))[None]
        with torch.no_grad():
            sdf = posed_sdf(identity, radii[subject : subject + 1], network, codes[scan : scan + 1], radii[subject : subject + 1], points)
        assert float(sdf.abs().mean()) * 250.0 < 0.3, (scan, float(sdf.abs().mean()) * 250.0)


def test_backward_fit_recovers_a_training_code_from_its_own_samples(trained):
    """From the mean code, the fit to a posed scan's front points deforms like that scan's
    training code, and better than the mean code or the other expression's code.

    Measured: 0.08 mm mean gap to the training code's canonical points, against 3.08 mm
    for the mean code and 4.40 mm for the subject's neutral code."""
    network, codes, data, identity, radii, _ = trained
    subject, posed_block = 1, EXPRESSIONS.index("smile")
    scan = data.scans.index((subject, posed_block))
    other = data.scans.index((subject, EXPRESSIONS.index("neutral_open")))
    rows = np.asarray(data.samples[subject].posed[posed_block][:, :3])
    points = torch.as_tensor(rows[rows[:, 2] > 0.0][:400])
    params = EvaluateFitParams(expression_steps=300, learning_rate=0.01, batch_points=0)
    fit = fit_backward_expression(identity, radii[subject, :], network, points, codes.mean(dim=0), params)

    assert fit.code.shape == (4,) and len(fit.losses) == 300 and fit.losses[-1] < fit.losses[0] / 5

    def canonical(code: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return network.deform(points[None], code[None], radii[subject : subject + 1])[0]

    target = canonical(codes[scan])

    def gap_mm(code: torch.Tensor) -> float:
        return float((canonical(code) - target).norm(dim=1).mean()) * 250.0

    assert gap_mm(fit.code) < 0.25 * min(gap_mm(codes.mean(dim=0)), gap_mm(codes[other])), (
        gap_mm(fit.code), gap_mm(codes.mean(dim=0)), gap_mm(codes[other]),
    )  # fmt: skip


def test_the_posed_mesh_is_marched_from_the_posed_sdf(trained):
    """The smile scan's mesh has its face cap moved by FACE_SHIFT and the back in place
    (measured: 0.28 mm and 0.23 mm mean off the moved and the unmoved sphere)."""
    network, codes, data, identity, radii, _ = trained
    subject = 2
    scan = data.scans.index((subject, EXPRESSIONS.index("smile")))
    bounds = np.array([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]], dtype=np.float32)
    mesh = reconstruct_posed(identity, radii[subject], network, codes[scan], bounds, 65)
    radius = RADII[subject]
    vertices = mesh.vertices
    cap = vertices[:, 2] > 0.6 * radius
    back = vertices[:, 2] < -0.3 * radius
    shifted = np.linalg.norm(vertices[cap] - FACE_SHIFT, axis=1) - radius
    assert cap.sum() > 50 and back.sum() > 50
    assert np.abs(shifted).mean() * 250 < 0.5, np.abs(shifted).mean() * 250
    assert np.abs(np.linalg.norm(vertices[back], axis=1) - radius).mean() * 250 < 0.5
