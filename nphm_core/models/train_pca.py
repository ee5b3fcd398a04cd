"""The linear baselines (stage ``train_pca``): Global PCA and Local PCA of the training
registrations, identity and expression.

Global PCA: a PCA of the neutral registrations and one of the expression deltas (posed
minus the same subject's neutral registration). Local PCA: the same data cut into
regions by the NPHM anchors, a PCA per region, blended with NPHM's Gaussian weights
(:func:`nphm_core.models.pca_models.fit_local_pca`); both collapse to linear models.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from nphm_core.models.config import IdentityModelParams, TrainPcaParams
from nphm_core.models.pca_models import HeadPCA, expression_deltas, fit_local_pca, fit_pca
from nphm_core.models.train_identity import training_anchors
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.scans.scan_io import load_scan

logger = logging.getLogger(__name__)

PCA_MODELS = ("global_pca", "local_pca")


def training_registrations(layout: Layout, subjects: list[SubjectId]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(neutral (S, V, 3), posed (E, V, 3), subject of each posed (E,)) registrations of
    the training subjects, canonical frame; the expressions are those sample_sdf used."""
    neutral, posed, owner = [], [], []
    for index, subject in enumerate(subjects):
        manifest = json.loads(layout.sample_manifest(subject).read_text())
        canonical = manifest["canonical_expression"]
        neutral.append(load_scan(layout.registration(ScanId(subject.subject, canonical))).vertices)
        for expression in manifest["expressions"]:
            if expression != canonical:
                posed.append(load_scan(layout.registration(ScanId(subject.subject, expression))).vertices)
                owner.append(index)
    if not posed:
        raise ValueError("no expression registrations of the training subjects (only canonical scans)")
    return np.stack(neutral), np.stack(posed), np.asarray(owner, dtype=np.int64)


def fit_baselines(
    layout: Layout,
    subjects: list[SubjectId],
    params: TrainPcaParams,
    anchor_params: IdentityModelParams,
    model_path: Callable[[str], Path] | None = None,
) -> dict:
    """Fit both baselines to ``subjects`` and save them (default: ``layout.pca_model``).

    A baseline the data cannot make (fewer than two expression scans, say) fails alone:
    its file is removed, so nothing stale stands in for it, and its entry says why.

    Returns:
        Per model its component counts, or ``{"error": reason}``; the subject and scan counts.
    """
    model_path = model_path or layout.pca_model
    try:
        neutral, posed, owner = training_registrations(layout, subjects)
    except ValueError as error:
        return _failed(model_path, {name: str(error) for name in PCA_MODELS}) | {"subjects": len(subjects)}
    deltas = expression_deltas(neutral, posed, owner)
    anchors = training_anchors(layout, neutral, anchor_params)
    template = neutral.mean(axis=0)
    regional = dict(
        anchor_positions=template[anchors.vertex_ids],
        template_vertices=template,
        components_per_region=params.local_components,
        blend_scale=anchor_params.blend_scale,
        global_distance_sq=anchor_params.global_distance_sq,
        coverage=params.coverage,
    )
    builders = {
        "global_pca": lambda: HeadPCA(fit_pca(neutral, params.identity_components), fit_pca(deltas, params.expression_components)),
        "local_pca": lambda: HeadPCA(fit_local_pca(neutral, **regional), fit_local_pca(deltas, **regional)),
    }
    summary, failures = {}, {}
    for name, build in builders.items():
        try:
            model = build()
        except ValueError as error:
            failures[name] = f"{error} ({len(subjects)} subjects, {len(posed)} expression scans)"
            continue
        model.save(model_path(name))
        summary[name] = {
            "identity_components": model.identity.components,
            "expression_components": model.expression.components,
        }
    summary.update(_failed(model_path, failures))
    summary.update(subjects=len(subjects), expression_scans=len(posed), regions=anchors.count)
    return summary


def _failed(model_path: Callable[[str], Path], reasons: dict[str, str]) -> dict:
    """Remove each failed baseline's file (a stale one must not stand in) and say why."""
    for name, reason in reasons.items():
        model_path(name).unlink(missing_ok=True)
        logger.warning("%s: not fitted: %s", name, reason)
    return {name: {"error": reason} for name, reason in reasons.items()}
