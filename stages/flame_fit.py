"""Stage ``flame_fit``: a FLAME-format model fitted jointly to each subject's expression scans."""
from __future__ import annotations

from nphm_core.pipeline.runner import fingerprint, run_stage
from nphm_core.registration.config import FlameFitParams
from nphm_core.registration.flame_fit import FlameFitStep, subject_items
from nphm_core.registration.metrics import flame_fit_metrics
from stages._common import finish, stage_main, start

SECTIONS = {"flame_fit": FlameFitParams}
"""The params sections this stage validates (besides ``base``)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("flame_fit", __doc__, SECTIONS, argv)
    params, layout = context.sections["flame_fit"], context.layout
    items, skipped, expressions = subject_items(layout)
    report = run_stage(
        "flame_fit", layout, FlameFitStep(layout, params, expressions, context.base.seed, context.base.threads),
        fingerprint(params, context.base.seed, context.computation), context.base.executor,
        items=items, skipped=skipped, record_path=lambda subject: layout.subject_record("flame_fit", subject),
    )
    finish(context, report, flame_fit_metrics(layout, report))


if __name__ == "__main__":
    main()
