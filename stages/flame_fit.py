"""Stage ``flame_fit``: a FLAME-format model fitted jointly to each subject's expression scans."""
from __future__ import annotations

import os
from collections import defaultdict

from nphm_core.flame_fit import FlameFitStep
from nphm_core.layout import SubjectId
from nphm_core.metrics import flame_fit_metrics
from nphm_core.params import FlameFitParams
from nphm_core.runner import fingerprint, run_stage, upstream_items
from stages._common import finish, start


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
    workers = 1 if context.base.executor.scheduler else min(context.base.executor.workers, max(1, len(items)))
    threads = max(1, (os.cpu_count() or 1) // workers)
    report = run_stage(
        "flame_fit", layout, FlameFitStep(layout, params, {s: tuple(e) for s, e in expressions.items()}, context.base.seed, threads),
        fingerprint(params, context.base.seed, context.code), context.base.executor,
        items=items, skipped=skipped, record_path=lambda subject: layout.subject_record("flame_fit", subject),
    )
    finish(context, report, flame_fit_metrics(layout, report))


if __name__ == "__main__":
    main()
