"""Stage ``sample_sdf``: identity and expression supervision of every training subject."""

from __future__ import annotations

from nphm_core.models.config import SampleSdfParams
from nphm_core.models.sample_sdf import SampleSdfStep, canonical_expressions, sample_sdf_metrics
from nphm_core.pipeline.runner import fingerprint, run_stage, scans_by_subject
from nphm_core.scans.split import SplitParams, split_subjects
from stages._common import finish, stage_main, start

SECTIONS = {"sample_sdf": SampleSdfParams, "split": SplitParams}
"""The params sections this stage validates (besides ``base``)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("sample_sdf", __doc__, SECTIONS, argv)
    params, layout = context.sections["sample_sdf"], context.layout
    registered = scans_by_subject(layout, "arap_refine")
    training, _ = split_subjects(registered.subjects, context.sections["split"].held_out)
    items, skipped = registered.items(training)
    canonical, unresolved = canonical_expressions(layout, params.canonical_expression, items, registered.expressions)
    items = {subject: value for subject, value in items.items() if subject.subject in canonical}
    expressions = {s: tuple(sorted(e)) for s, e in registered.expressions.items()}
    step = SampleSdfStep(layout, params, context.base.seed, expressions, canonical)
    report = run_stage(
        "sample_sdf",
        layout,
        step,
        fingerprint(params, context.base.seed, context.computation),
        context.base.executor,
        items=items,
        skipped=skipped + unresolved,
        record_path=lambda subject: layout.subject_record("sample_sdf", subject),
    )
    finish(context, report, sample_sdf_metrics(report))


if __name__ == "__main__":
    main()
