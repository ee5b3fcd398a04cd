"""Stage ``sample_sdf``: identity and expression supervision of every training subject."""

from __future__ import annotations

from collections import defaultdict

from nphm_core.layout import SubjectId
from nphm_core.metrics import sample_sdf_metrics
from nphm_core.params import SampleSdfParams, SplitParams
from nphm_core.runner import SKIPPED, ItemRecord, fingerprint, read_report, run_stage
from nphm_core.sample_sdf import SampleSdfStep
from nphm_core.split import split_subjects
from stages._common import finish, start


def main(argv: list[str] | None = None) -> None:
    context = start("sample_sdf", __doc__, {"sample_sdf": SampleSdfParams, "split": SplitParams}, argv)
    params, layout = context.sections["sample_sdf"], context.layout
    registrations = read_report(layout, "arap_refine").records
    training, _ = split_subjects(
        (SubjectId(record.item_id.subject) for record in registrations), context.sections["split"].held_out
    )
    expressions, upstream = defaultdict(list), defaultdict(list)
    for record in registrations:
        if record.ok:
            expressions[record.item_id.subject].append(record.item_id.expression)
            upstream[record.item_id.subject].append(record.fingerprint)
    items = {SubjectId(s): fingerprint(sorted(upstream[s])) for s in map(str, training) if s in expressions}
    skipped = [
        ItemRecord(str(s), SKIPPED, reason="arap_refine: no registered scan")
        for s in training
        if str(s) not in expressions
    ]
    step = SampleSdfStep(layout, params, context.base.seed, {s: tuple(sorted(e)) for s, e in expressions.items()})
    report = run_stage(
        "sample_sdf",
        layout,
        step,
        fingerprint(params, context.base.seed, context.code),
        context.base.executor,
        items=items,
        skipped=skipped,
        record_path=lambda subject: layout.subject_record("sample_sdf", subject),
    )
    finish(context, report, sample_sdf_metrics(report))


if __name__ == "__main__":
    main()
