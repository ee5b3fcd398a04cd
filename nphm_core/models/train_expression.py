"""Training of the forward deformation field and per-scan expression codes (paper sec. 4.2).

The identity model is frozen: each scan's identity features [z_glob, z_1..z_K, a_1..a_K]
come from its subject's trained identity code. Each step draws a batch of scans and, per
scan, (neutral, posed) pairs of its training share; the loss is the squared error of
x + F_ex(x) against the posed point plus the squared norm of the expression code. The
held-back pairs of every scan give the metric.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import torch

from nphm_core.core.atomic import write_json
from nphm_core.core.layout import Layout, SubjectId
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT
from nphm_core.models.config import ExpressionModelParams, TrainExpressionParams
from nphm_core.models.expression_network import ExpressionNetwork
from nphm_core.models.sample_sdf import SubjectSamples
from nphm_core.models.train_identity import IdentityModel
from nphm_core.models.training import CodeTable, Distributed, Trainer, TrainingError, TrainingResult, load_checkpoint

EXPRESSION_TERMS = ("correspondence", "code")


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

    def __call__(self, step: int) -> dict[str, torch.Tensor]:
        device = self.context.device
        scans = self.context.share(self.batch_scans(step))
        pairs = []
        for scan in scans:
            subject, block = self.data.scans[int(scan)]
            rng = np.random.default_rng([self.seed, step, int(scan)])
            pairs.append(self.data.samples[subject].training_pairs(block, self.params.pairs, rng))
        pairs = torch.as_tensor(np.stack(pairs), device=device)
        subjects = torch.as_tensor([self.data.scans[int(s)][0] for s in scans], device=device)
        codes = self.codes(torch.as_tensor(scans, device=device))
        posed = self.network.deform(pairs[..., :3], codes, self.identity_features[subjects])
        return {
            "correspondence": ((posed - pairs[..., 3:]) ** 2).sum(dim=-1).mean(),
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
    trainer = Trainer(
        network,
        codes,
        {"correspondence": params.correspondence_weight, "code": params.code_weight},
        params.optimiser,
        layout.checkpoint("expression", model),
        layout.training_log_dir("expression", model),
        run_fingerprint,
        context,
    )
    result = trainer.run(ExpressionObjective(network, codes, features, data, params, seed, context), on_step)
    if context.is_main:
        write_json(
            layout.model_description("expression", model),
            {
                "scans": data.names,
                "network": model_params.model_dump(mode="json"),
                "identity_features": int(features.shape[1]),
                "steps": result.steps,
            },
        )
    return network, codes, data, result


def held_back_error_mm(
    network: ExpressionNetwork, codes: torch.Tensor, features: torch.Tensor, data: ExpressionData
) -> dict[str, float]:
    """Mean and median distance (mm) of predicted posed points to the held-back posed points."""
    errors = []
    device = codes.device
    with torch.no_grad():
        for scan, (subject, block) in enumerate(data.scans):
            pairs = torch.as_tensor(data.samples[subject].held_back_pairs(block), device=device)
            if not len(pairs):
                continue
            posed = network.deform(pairs[None, :, :3], codes[scan : scan + 1], features[subject : subject + 1])[0]
            errors.append(((posed - pairs[:, 3:]).norm(dim=-1) * MM_PER_CANONICAL_UNIT).cpu().numpy())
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
    terms, pairs per second of this session's steps) and the held-back pairs' error (mm)."""
    with torch.no_grad():
        features = identity.network.identity_features(identity.codes)
    steps_run = result.steps - result.resumed_from
    return {
        "model": model,
        "scans": len(data.scans),
        "steps": result.steps,
        "processes": distributed.world_size,
        "device": str(distributed.device),
        "final_loss": result.final_terms,
        "points_per_second": params.batch_scans * params.pairs * steps_run / result.seconds if steps_run and result.seconds else None,
        **held_back_error_mm(network.eval(), codes, features, data),
    }
