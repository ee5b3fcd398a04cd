"""Stage ``tune_pca``: choose the ridge weight of the Global and Local PCA fits on
validation subjects (the last training subjects, left out of a refit of both baselines)."""

from __future__ import annotations

import hashlib
import sys

from nphm_core.atomic import write_json
from nphm_core.params import EvaluateParams, ModelParams, TrainPcaParams, TunePcaParams
from nphm_core.runner import fingerprint, read_report, run_stage, scans_by_subject
from nphm_core.train_pca import PCA_MODELS, fit_baselines
from nphm_core.tune_pca import TunePcaStep, choose_regularisation, split_validation
from stages._common import finish, start, torch_threads_per_worker


def main(argv: list[str] | None = None) -> None:
    sections = {"tune_pca": TunePcaParams, "train_pca": TrainPcaParams, "nphm": ModelParams, "evaluate": EvaluateParams}
    context = start("tune_pca", __doc__, sections, argv)
    layout, params = context.layout, context.sections["tune_pca"]
    training = [record.item_id for record in read_report(layout, "sample_sdf").records if record.ok]
    try:
        refit, validation = split_validation(training, params.validation_subjects)
    except ValueError as error:
        print(f"tune_pca: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    fit_baselines(
        layout, refit, context.sections["train_pca"], context.sections["nphm"].identity, layout.validation_pca_model
    )
    models = hashlib.sha256(b"".join(layout.validation_pca_model(name).read_bytes() for name in PCA_MODELS))
    registered = scans_by_subject(layout, "arap_refine")
    items, skipped = registered.items(validation)
    grid = tuple(params.regularisation_grid)
    step = TunePcaStep(
        layout,
        context.sections["evaluate"],
        grid,
        params.metric_points,
        context.base.seed,
        {subject: tuple(sorted(expressions)) for subject, expressions in registered.expressions.items()},
        torch_threads_per_worker(context, len(items)),
    )
    evaluate = context.sections["evaluate"]
    # Only the evaluate keys this stage reads (as listed in dvc.yaml): the depth input and the linear fit.
    inputs = evaluate.model_dump(
        mode="json", include={"depth_size", "fov_deg", "max_incidence_deg", "points", "noise_mm", "min_points"}
    )
    linear_fit = evaluate.fit.model_dump(
        mode="json", include={"linear_iterations", "linear_landmark_weight", "cutoff_mm"}
    )
    report = run_stage(
        "tune_pca", layout, step,
        fingerprint(params, inputs, linear_fit, context.base.seed, context.code, models.hexdigest()),
        context.base.executor, items=items, skipped=skipped,
        record_path=lambda subject: layout.subject_record("tune_pca", subject),
    )  # fmt: skip
    try:
        chosen = choose_regularisation(report, grid)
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
