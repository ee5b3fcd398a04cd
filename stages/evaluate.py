"""Stage ``evaluate``: fit every model to a single frontal depth map of each held-out scan,
measure against the scans, write ``metrics/evaluate.json`` and ``reports/evaluation.md``."""

from __future__ import annotations

import hashlib

from nphm_core.evaluate import EvaluateStep
from nphm_core.layout import Layout
from nphm_core.metrics import evaluate_metrics
from nphm_core.params import EvaluateParams, FlameFitParams, SampleSdfParams, SplitParams
from nphm_core.report import write_report
from nphm_core.runner import fingerprint, run_stage, scans_by_subject
from nphm_core.split import split_subjects
from nphm_core.tune_pca import read_regularisation
from stages._common import finish, start, torch_threads_per_worker


def model_artifacts_fingerprint(layout: Layout, methods: list[str]) -> str:
    """Hash of the trained artifacts the methods read, so retrained models refit."""
    paths = {
        "nphm": [layout.checkpoint("identity", "nphm"), layout.checkpoint("expression", "nphm")],
        "npm": [layout.checkpoint("identity", "npm"), layout.checkpoint("expression", "npm")],
        "global_pca": [layout.pca_model("global_pca"), layout.pca_regularisation()],
        "local_pca": [layout.pca_model("local_pca"), layout.pca_regularisation()],
        "flame": [layout.template_model()],
    }
    digest = hashlib.sha256()
    for method in methods:
        for path in paths[method]:
            digest.update(path.read_bytes() if path.exists() else b"missing")
    return digest.hexdigest()[:16]


def main(argv: list[str] | None = None) -> None:
    sections = {
        "evaluate": EvaluateParams,
        "split": SplitParams,
        "sample_sdf": SampleSdfParams,
        "flame_fit": FlameFitParams,
    }
    context = start("evaluate", __doc__, sections, argv)
    layout, params = context.layout, context.sections["evaluate"]
    canonical = context.sections["sample_sdf"].canonical_expression
    registered = scans_by_subject(layout, "arap_refine")
    _, held_out = split_subjects(registered.subjects, context.sections["split"].held_out)
    items, skipped = registered.items(held_out)
    expressions = registered.expressions
    ordered = {s: tuple(sorted(e, key=lambda name: (name != canonical, name))) for s, e in expressions.items()}
    regularisation = read_regularisation(layout)
    step = EvaluateStep(
        layout,
        params,
        context.sections["flame_fit"],
        canonical,
        context.base.seed,
        ordered,
        regularisation,
        torch_threads_per_worker(context, len(items)),
    )
    stage_fingerprint = fingerprint(
        params,
        context.sections["flame_fit"],
        canonical,
        context.base.seed,
        context.code,
        model_artifacts_fingerprint(layout, params.methods),
    )
    report = run_stage(
        "evaluate", layout, step, stage_fingerprint, context.base.executor,
        items=items, skipped=skipped, record_path=lambda subject: layout.subject_record("evaluate", subject),
    )  # fmt: skip
    metrics = evaluate_metrics(report, canonical, params.methods)
    write_report(layout, metrics, report, params.methods, canonical, [s.subject for s in held_out], regularisation)
    finish(context, report, metrics)


if __name__ == "__main__":
    main()
