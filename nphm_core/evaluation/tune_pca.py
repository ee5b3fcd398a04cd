"""Choosing the ridge weight of the PCA fits on validation subjects (stage ``tune_pca``).

Global and Local PCA are fitted to a depth map with a ridge on their coefficients
(:func:`nphm_core.evaluation.fit_linear.fit_linear_model`); the weight trades closeness to the
sparse, partial points against staying near the mean head, and no argument from the
noise level fixes it (the residuals are dominated by model error, which is correlated
across points). Choosing it on the held-out people would tune the baselines on the test
set, so it is chosen here instead: the last ``validation_subjects`` training subjects are
left out, both baselines refitted on the others, every validation scan's depth map (the
evaluation's own input, :func:`nphm_core.evaluation.evaluate.depth_input`) fitted at each weight of
the grid, and the weight with the lowest mean face-region L1-Chamfer kept per model. The
``evaluate`` stage then fits the final baselines (all training subjects) with it.
"""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np

from nphm_core.evaluation.config import EvaluateParams
from nphm_core.evaluation.evaluate import (
    compare,
    depth_input,
    linear_reconstruction,
    registration_topology,
    scan_truth,
)
from nphm_core.models.pca_models import HeadPCA
from nphm_core.models.train_pca import PCA_MODELS
from nphm_core.pipeline.errors import ScanError
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.pipeline.runner import StageReport
from nphm_core.pipeline.threads import pin_threads
from nphm_core.scans.canonical import load_canonical_scan

logger = logging.getLogger(__name__)


def split_validation(training: list[SubjectId], count: int) -> tuple[list[SubjectId], list[SubjectId]]:
    """(refit, validation): the last ``count`` training subjects in sorted order validate.

    Raises:
        ValueError: fewer than two subjects would be left to refit a PCA on.
    """
    ordered = sorted(set(training))
    if len(ordered) - count < 2:
        raise ValueError(
            f"tune_pca.validation_subjects is {count} but there are {len(ordered)} training subjects; "
            "a PCA refit needs at least 2 left"
        )
    return ordered[: len(ordered) - count], ordered[len(ordered) - count :]


@dataclasses.dataclass(frozen=True)
class TunePcaStep:
    """Picklable per-subject work: every validation scan fitted by both refitted baselines
    at every weight; returns ``{"face_chamfer_l1_mm": {model: {weight: [per scan]}}}``
    (weights as strings, mm) and the scans that gave no depth input."""

    layout: Layout
    evaluate: EvaluateParams
    grid: tuple[float, ...]
    metric_points: int
    seed: int
    expressions: dict[str, tuple[str, ...]]
    models: tuple[str, ...] = PCA_MODELS  # the baselines the refit could make
    threads: int = 1

    def __call__(self, subject: SubjectId) -> dict:
        pin_threads(self.threads)
        layout = self.layout
        topology = registration_topology(layout)
        models = {name: HeadPCA.load(layout.validation_pca_model(name)) for name in self.models}
        rng = np.random.default_rng([self.seed, int.from_bytes(subject.subject.encode(), "little") % 2**32])
        chamfer: dict[str, dict[str, list[float]]] = {name: {str(w): [] for w in self.grid} for name in self.models}
        unusable: dict[str, str] = {}
        for expression in self.expressions[subject.subject]:
            scan_id = ScanId(subject.subject, expression)
            scan = load_canonical_scan(layout, scan_id)
            try:
                observed = depth_input(layout, scan_id, scan, self.evaluate, rng)
            except ScanError as error:
                unusable[str(scan_id)] = str(error)
                continue
            truth = scan_truth(layout, scan_id, scan, self.metric_points, rng)
            for name, model in models.items():
                for weight in self.grid:
                    fitted = linear_reconstruction(model, observed, topology, self.evaluate.fit, weight)
                    method = f"{name}@{weight:g}"
                    metrics = compare(fitted, truth, topology["face_mask"], self.metric_points, self.seed, scan_id, method)
                    chamfer[name][str(weight)].append(metrics["face"]["chamfer_l1_mm"])
        if len(unusable) == len(self.expressions[subject.subject]):
            raise ScanError(f"{subject.subject}: no scan gave a usable depth input ({next(iter(unusable.values()))})")
        return {"face_chamfer_l1_mm": chamfer, "unusable_scans": unusable}


def choose_regularisation(report: StageReport, grid: tuple[float, ...], refit: dict) -> dict[str, dict]:
    """Per model, the weight of lowest mean face L1-Chamfer over every validation scan.

    Args:
        report: the validation fits.
        grid: the weights tried.
        refit: :func:`~nphm_core.models.train_pca.fit_baselines`' summary of the refit: a
            model it could not make keeps its ``{"error": reason}``.

    Returns:
        ``{model: {"regularisation": chosen weight, "face_chamfer_l1_mm": {weight: mean},
        "scans": n}}`` or ``{model: {"error": reason}}``; ties go to the larger weight (the
        more conservative fit).

    Raises:
        ValueError: a model was refitted but no validation subject succeeded.
    """
    chosen = {name: {"error": f"refit on the other training subjects: {refit[name]['error']}"} for name in PCA_MODELS if "error" in refit[name]}
    done = [record for record in report.records if record.ok]
    if not done and len(chosen) < len(PCA_MODELS):
        raise ValueError("no validation subject was fitted; see the tune_pca report")
    for name in (name for name in PCA_MODELS if name not in chosen):
        per_weight = {
            weight: [value for record in done for value in record.values["face_chamfer_l1_mm"][name][str(weight)]]
            for weight in grid
        }
        means = {weight: float(np.mean(values)) for weight, values in per_weight.items()}
        best = min(sorted(grid, reverse=True), key=lambda weight: means[weight])
        chosen[name] = {
            "regularisation": best,
            "face_chamfer_l1_mm": {str(weight): mean for weight, mean in means.items()},
            "scans": len(per_weight[best]),
        }
        logger.info("%s: ridge weight %g (validation face chamfer %.3f mm)", name, best, means[best])
    return chosen


def read_regularisation(layout: Layout) -> dict[str, float]:
    """The chosen weight per model from ``tune_pca``'s output; empty where it is missing
    (the evaluation then reports the linear baselines as failed, naming the file)."""
    path = layout.pca_regularisation()
    try:
        chosen = json.loads(path.read_text())
        return {name: float(chosen[name]["regularisation"]) for name in PCA_MODELS if "regularisation" in chosen.get(name, {})}
    except (OSError, ValueError, KeyError, TypeError) as error:
        logger.warning("%s: no chosen ridge weights (%s)", path, error)
        return {}
