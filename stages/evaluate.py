"""Stage ``evaluate``: fit every model to a single frontal depth map of each held-out scan,
measure against the scans, write ``metrics/evaluate.json`` and ``reports/evaluation.md``."""

from __future__ import annotations

import sys

from nphm_core.evaluation.config import METHODS, EvaluateParams
from nphm_core.evaluation.evaluate import EvaluateStep, model_artifacts_fingerprint
from nphm_core.evaluation.metrics import evaluate_metrics, headline_figures
from nphm_core.evaluation.report import write_report
from nphm_core.evaluation.tune_pca import read_regularisation
from nphm_core.models.config import SampleSdfParams
from nphm_core.models.sample_sdf import canonical_expressions
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.provenance import provenance
from nphm_core.pipeline.runner import fingerprint, run_stage, scans_by_subject
from nphm_core.registration.config import FlameFitParams
from nphm_core.scans.split import SplitParams, split_subjects
from stages._common import finish, stage_main, start

SECTIONS = {"evaluate": EvaluateParams, "split": SplitParams, "sample_sdf": SampleSdfParams, "flame_fit": FlameFitParams}
"""The params sections this stage validates (besides ``base``)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("evaluate", __doc__, SECTIONS, argv)
    layout, params = context.layout, context.sections["evaluate"]
    canonical_value = context.sections["sample_sdf"].canonical_expression
    registered = scans_by_subject(layout, "arap_refine")
    _, held_out = split_subjects(registered.subjects, context.sections["split"].held_out)
    if not held_out:
        print(
            f"evaluate: no held-out subject (split.held_out is 0); nothing evaluated, "
            f"{layout.evaluation_report()} and {layout.metrics('evaluate')} kept as they were",
            file=sys.stderr,
        )
        raise SystemExit(1)
    items, skipped = registered.items(held_out)
    canonical, unresolved = canonical_expressions(layout, canonical_value, items, registered.expressions)
    items = {subject: value for subject, value in items.items() if subject.subject in canonical}
    ordered = {
        s: tuple(sorted(e, key=lambda name, s=s: (name != canonical.get(s), name)))
        for s, e in registered.expressions.items()
    }
    regularisation = read_regularisation(layout)
    step = EvaluateStep(
        layout,
        params,
        context.sections["flame_fit"],
        canonical,
        context.base.seed,
        ordered,
        regularisation,
        context.base.threads,
    )
    stage_fingerprint = fingerprint(
        params,
        context.sections["flame_fit"],
        canonical_value,
        context.base.seed,
        context.computation,
        model_artifacts_fingerprint(layout, params.methods),
    )
    report = run_stage(
        "evaluate", layout, step, stage_fingerprint, context.base.executor,
        items=items, skipped=skipped + unresolved, record_path=lambda subject: layout.subject_record("evaluate", subject),
    )  # fmt: skip
    metrics = evaluate_metrics(report, params.methods, context.base.seed)
    origin = provenance(layout.root, context.params_path, context.base.threads)
    write_report(
        layout, metrics, report, params.methods, [s.subject for s in held_out], regularisation, origin, context.base.seed
    )
    for method in METHODS:  # every one, as dvc.yaml declares them: None for one not fitted
        write_json(layout.headline_metrics(method), headline_figures(metrics, method))
    finish(context, report, metrics)


if __name__ == "__main__":
    main()
