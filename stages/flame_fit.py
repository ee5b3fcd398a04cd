"""Stage ``flame_fit``: a FLAME-format model fitted jointly to each subject's expression scans."""
from __future__ import annotations

from collections import defaultdict

from nphm_core.flame_fit import FlameFitStep
from nphm_core.layout import SubjectId
from nphm_core.metrics import flame_fit_metrics
from nphm_core.params import FlameFitParams
from nphm_core.runner import fingerprint, run_stage, upstream_items
from stages._common import finish, start, torch_threads_per_worker


def main(argv: list[str] | None = None) -> None:
    context = start("flame_fit", __doc__, {"flame_fit": FlameFitParams}, argv)
    params, layout = context.sections["flame_fit"], context.layout
    ready, skipped = upstream_items(layout, "rigid_align")
    # A subject is fitted on the scans that reached rigid_align; those that did not stay skipped.
    expressions, upstream = defaultdict(list), defaultdict(list)
    for scan_id, scan_fingerprint in sorted(ready.items()):
        expressions[scan_id.subject].append(scan_id.expression)
        upstream[scan_id.subject].append(scan_fingerprint)
    items = {SubjectId(subject): fingerprint(upstream[subject]) for subject in expressions}
    report = run_stage(
        "flame_fit", layout, FlameFitStep(layout, params, {s: tuple(e) for s, e in expressions.items()}, context.base.seed, torch_threads_per_worker(context, len(items))),
        fingerprint(params, context.base.seed, context.code), context.base.executor,
        items=items, skipped=skipped, record_path=lambda subject: layout.subject_record("flame_fit", subject),
    )
    finish(context, report, flame_fit_metrics(layout, report))


if __name__ == "__main__":
    main()
