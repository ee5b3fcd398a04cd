"""Training of the forward deformation field and per-scan expression codes (paper sec. 4.2).

The identity model is frozen: each scan's identity features [z_glob, z_1..z_K, a_1..a_K]
come from its subject's trained identity code. Each step draws a batch of scans and, per
scan, (neutral, posed) pairs of its training share; the loss is the squared error of
x + F_ex(x) against the posed point plus the squared norm of the expression code. The
held-back pairs of every scan give the metric.

A backward-deformation model (``--model imface``, :mod:`~nphm_core.models.backward_deformation`)
trains the same network the other way: the pairs read from posed to neutral, and a second
term |SDF_id(x + B(x))| at surface points of the posed scan, with the identity network of
the model it deforms into frozen. The SDF term is the posed-space supervision ImFace
trains on; the pairs are kept because they pin down the deformation where the SDF alone
leaves it free (any tangential slide along the surface has the same SDF).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import torch

from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT
from nphm_core.models.backward_deformation import posed_sdf
from nphm_core.models.config import (
    BACKWARD_MODELS,
    ExpressionModelParams,
    TrainExpressionParams,
    deformation_direction,
)
from nphm_core.models.expression_network import ExpressionNetwork
from nphm_core.models.identity_model import IdentityModel
from nphm_core.models.identity_network import IdentityNetwork
from nphm_core.models.sample_sdf import SubjectSamples
from nphm_core.models.training import CodeTable, Distributed, Trainer, TrainingError, TrainingResult, load_checkpoint
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.layout import Layout, SubjectId


@dataclasses.dataclass
class ExpressionData:
    """The training scans: (subject index into the identity model, expression block)."""

    samples: list[SubjectSamples]
    scans: list[tuple[int, int]]
    names: list[str]  # "subject/expression" per scan, the code table's order


def load_expression_data(layout: Layout, identity: IdentityModel) -> ExpressionData:
    """Every expression block of every subject the identity model was trained on."""
    try:
        samples = [SubjectSamples(layout, SubjectId(subject)) for subject in identity.subjects]
    except ValueError as error:
        raise TrainingError(str(error)) from None
    scans, names = [], []
    for index, subject in enumerate(samples):
        for block, expression in enumerate(subject.manifest["expressions"]):
            scans.append((index, block))
            names.append(f"{subject.subject}/{expression}")
    return ExpressionData(samples, scans, names)


@dataclasses.dataclass
class ExpressionObjective:
    """Loss terms of one step for this rank's share of the global batch."""

    network: ExpressionNetwork
    codes: CodeTable
    identity_features: torch.Tensor  # (S, F) frozen
    data: ExpressionData
    params: TrainExpressionParams
    seed: int
    context: Distributed

    def batch_scans(self, step: int) -> np.ndarray:
        count = len(self.data.scans)
        rng = np.random.default_rng([self.seed, step])
        return rng.choice(count, size=self.params.batch_scans, replace=self.params.batch_scans > count)

    def draw(self, step: int) -> tuple[np.ndarray, torch.Tensor, torch.Tensor, torch.Tensor]:
        """This rank's scans of the step, their (n, pairs, 6) training pairs, (n,) subject
        indices and (n, expression_dim) codes."""
        device = self.context.device
        scans = self.context.share(self.batch_scans(step))
        pairs = []
        for scan in scans:
            subject, block = self.data.scans[int(scan)]
            rng = np.random.default_rng([self.seed, step, int(scan)])
            pairs.append(self.data.samples[subject].training_pairs(block, self.params.pairs, rng))
        pairs = torch.as_tensor(np.stack(pairs), device=device)
        subjects = torch.as_tensor([self.data.scans[int(s)][0] for s in scans], device=device)
        return scans, pairs, subjects, self.codes(torch.as_tensor(scans, device=device))

    def __call__(self, step: int) -> dict[str, torch.Tensor]:
        _, pairs, subjects, codes = self.draw(step)
        posed = self.network.deform(pairs[..., :3], codes, self.identity_features[subjects])
        return {
            "correspondence": ((posed - pairs[..., 3:]) ** 2).sum(dim=-1).mean(),
            "code": (codes**2).sum(dim=-1).mean(),
        }


@dataclasses.dataclass
class BackwardObjective(ExpressionObjective):
    """Loss terms of a backward deformation: posed -> neutral pairs and the posed SDF.

    ``identity`` is the frozen identity network and ``identity_codes`` its (S, D) training
    codes, one per subject of ``data``.
    """

    identity: IdentityNetwork
    identity_codes: torch.Tensor

    def __call__(self, step: int) -> dict[str, torch.Tensor]:
        scans, pairs, subjects, codes = self.draw(step)
        surface = []
        for scan in scans:
            subject, block = self.data.scans[int(scan)]
            rng = np.random.default_rng([self.seed, step, int(scan), 1])
            surface.append(self.data.samples[subject].posed_surface_points(block, self.params.backward.surface_points, rng))
        surface = torch.as_tensor(np.stack(surface)[..., :3], device=pairs.device)
        features = self.identity_features[subjects]
        neutral = self.network.deform(pairs[..., 3:], codes, features)
        sdf = posed_sdf(self.identity, self.identity_codes[subjects], self.network, codes, features, surface)
        return {
            "correspondence": ((neutral - pairs[..., :3]) ** 2).sum(dim=-1).mean(),
            "surface": sdf.abs().mean(),
            "code": (codes**2).sum(dim=-1).mean(),
        }


def train_expression_model(
    layout: Layout,
    model: str,
    model_params: ExpressionModelParams,
    params: TrainExpressionParams,
    identity: IdentityModel,
    seed: int,
    context: Distributed,
    run_fingerprint: str,
    on_step=None,
) -> tuple[ExpressionNetwork, CodeTable, ExpressionData, TrainingResult]:
    """Train (or resume) the expression network of ``model`` with its identity frozen."""
    data = load_expression_data(layout, identity)
    with torch.no_grad():
        features = identity.network.identity_features(identity.codes).to(context.device)
    torch.manual_seed(seed)
    network = ExpressionNetwork(model_params, features.shape[1]).to(context.device)
    generator = torch.Generator().manual_seed(seed)
    codes = CodeTable(len(data.scans), model_params.expression_dim, params.optimiser.code_init_std, generator).to(
        context.device
    )
    weights = {"correspondence": params.correspondence_weight, "code": params.code_weight}
    objective = ExpressionObjective(network, codes, features, data, params, seed, context)
    if model in BACKWARD_MODELS:
        identity.network.requires_grad_(False)
        weights["surface"] = params.backward.surface_weight
        objective = BackwardObjective(
            network, codes, features, data, params, seed, context, identity.network, identity.codes.to(context.device)
        )
    trainer = Trainer(
        network,
        codes,
        weights,
        params.optimiser,
        layout.checkpoint("expression", model),
        layout.training_log_dir("expression", model),
        run_fingerprint,
        context,
    )
    result = trainer.run(objective, on_step)
    if context.is_main:
        write_json(
            layout.model_description("expression", model),
            {
                "scans": data.names,
                "network": model_params.model_dump(mode="json"),
                "identity_features": int(features.shape[1]),
                "direction": deformation_direction(model),
                "steps": result.steps,
            },
        )
    return network, codes, data, result


def held_back_error_mm(
    network: ExpressionNetwork,
    codes: torch.Tensor,
    features: torch.Tensor,
    data: ExpressionData,
    backward: bool = False,
) -> dict[str, float]:
    """Mean and median distance (mm) of the deformed held-back points to their partners:
    neutral carried to posed, or (``backward``) posed carried to neutral."""
    errors = []
    device = codes.device
    start, end = (slice(3, 6), slice(0, 3)) if backward else (slice(0, 3), slice(3, 6))
    with torch.no_grad():
        for scan, (subject, block) in enumerate(data.scans):
            pairs = torch.as_tensor(data.samples[subject].held_back_pairs(block), device=device)
            if not len(pairs):
                continue
            moved = network.deform(pairs[None, :, start], codes[scan : scan + 1], features[subject : subject + 1])[0]
            errors.append(((moved - pairs[:, end]).norm(dim=-1) * MM_PER_CANONICAL_UNIT).cpu().numpy())
    if not errors:
        raise TrainingError("no held-back pairs to measure (sample_sdf.held_back_share is 0)")
    errors = np.concatenate(errors)
    return {"held_back_error_mm_mean": float(errors.mean()), "held_back_error_mm_median": float(np.median(errors))}


@dataclasses.dataclass
class ExpressionModel:
    network: ExpressionNetwork
    codes: torch.Tensor  # (E, expression_dim) training codes
    scans: list[str]


def load_expression_model(layout: Layout, model: str, device: torch.device | str = "cpu") -> ExpressionModel:
    """The trained deformation network and codes of ``model`` (missing artifacts raise, named)."""
    path = layout.model_description("expression", model)
    try:
        description = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise TrainingError(f"{path}: expression model of '{model}' missing or unreadable ({error})") from None
    state = load_checkpoint(layout.checkpoint("expression", model), device)
    network = ExpressionNetwork(ExpressionModelParams.model_validate(description["network"]), description["identity_features"])
    network.load_state_dict(state["network"])
    network.to(device).eval()
    return ExpressionModel(network, state["codes"]["embedding.weight"].to(device), description["scans"])


def expression_training_metrics(
    model: str,
    network: ExpressionNetwork,
    codes: torch.Tensor,
    identity: IdentityModel,
    data: ExpressionData,
    params: TrainExpressionParams,
    result: TrainingResult,
    distributed: Distributed,
) -> dict:
    """``metrics/train_expression(_npm).json``: the run (steps, processes, device, final loss
    terms, points (pairs, and posed surface points of a backward model) per second of this
    session's steps) and the held-back pairs' error (mm) in the model's direction."""
    with torch.no_grad():
        features = identity.network.identity_features(identity.codes)
    steps_run = result.steps - result.resumed_from
    points = params.pairs + (params.backward.surface_points if model in BACKWARD_MODELS else 0)
    return {
        "model": model,
        "scans": len(data.scans),
        "steps": result.steps,
        "processes": distributed.world_size,
        "device": str(distributed.device),
        "final_loss": result.final_terms,
        "points_per_second": params.batch_scans * points * steps_run / result.seconds if steps_run and result.seconds else None,
        "direction": deformation_direction(model),
        **held_back_error_mm(network.eval(), codes, features, data, backward=model in BACKWARD_MODELS),
    }
