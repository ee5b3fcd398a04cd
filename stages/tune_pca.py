"""Stage ``tune_pca``: choose the ridge weight of the Global and Local PCA fits on
validation subjects (the last training subjects, left out of a refit of both baselines)."""

from __future__ import annotations

import hashlib
import sys

from nphm_core.evaluation.config import EvaluateParams, TunePcaParams
from nphm_core.evaluation.tune_pca import TunePcaStep, choose_regularisation, split_validation
from nphm_core.models.config import ModelParams, TrainPcaParams
from nphm_core.models.train_pca import PCA_MODELS, fit_baselines
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.params import select
from nphm_core.pipeline.runner import fingerprint, read_report, run_stage, scans_by_subject
from stages._common import finish, stage_main, start

SECTIONS = {"tune_pca": TunePcaParams, "train_pca": TrainPcaParams, "nphm": ModelParams, "evaluate": EvaluateParams}
"""The params sections this stage validates (besides ``base``)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("tune_pca", __doc__, SECTIONS, argv)
    layout, params = context.layout, context.sections["tune_pca"]
    training = [record.item_id for record in read_report(layout, "sample_sdf").records if record.ok]
    try:
        refit, validation = split_validation(training, params.validation_subjects)
    except ValueError as error:
        print(f"tune_pca: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    refitted = fit_baselines(
        layout, refit, context.sections["train_pca"], context.sections["nphm"].identity, layout.validation_pca_model
    )
    available = tuple(name for name in PCA_MODELS if "error" not in refitted[name])
    models = hashlib.sha256(b"".join(layout.validation_pca_model(name).read_bytes() for name in available))
    registered = scans_by_subject(layout, "arap_refine")
    items, skipped = registered.items(validation) if available else ({}, [])
    grid = tuple(params.regularisation_grid)
    step = TunePcaStep(
        layout,
        context.sections["evaluate"],
        grid,
        params.metric_points,
        context.base.seed,
        {subject: tuple(sorted(expressions)) for subject, expressions in registered.expressions.items()},
        available,
        context.base.threads,
    )
    evaluate_inputs = select(context.sections["evaluate"], context.declared("evaluate"))  # the keys dvc.yaml lists
    report = run_stage(
        "tune_pca", layout, step,
        fingerprint(params, evaluate_inputs, context.base.seed, context.computation, models.hexdigest()),
        context.base.executor, items=items, skipped=skipped,
        record_path=lambda subject: layout.subject_record("tune_pca", subject),
    )  # fmt: skip
    try:
        chosen = choose_regularisation(report, grid, refitted)
    except ValueError as error:
        print(f"tune_pca: {error} ({layout.report('tune_pca')})", file=sys.stderr)
        raise SystemExit(1) from None
    write_json(layout.pca_regularisation(), chosen)
    finish(
        context,
        report,
        {**chosen, "validation_subjects": [s.subject for s in validation], "refit_subjects": len(refit)},
    )


if __name__ == "__main__":
    main()
