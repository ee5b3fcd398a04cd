"""Stage ``arap_refine``: per-scan ARAP refinement of the FLAME fit on an upsampled face."""
from __future__ import annotations

from nphm_core.pipeline.runner import fingerprint, run_stage
from nphm_core.registration.arap_refine import ArapRefineStep, refinement_items, registration_topology, write_topology
from nphm_core.registration.config import ArapRefineParams
from nphm_core.registration.metrics import arap_refine_metrics
from nphm_core.scans.morphable import template_model
from stages._common import finish, stage_main, start

SECTIONS = {"arap_refine": ArapRefineParams}
"""The params sections this stage validates (besides ``base``)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("arap_refine", __doc__, SECTIONS, argv)
    params, layout = context.sections["arap_refine"], context.layout
    items, skipped = refinement_items(layout)
    if items:
        write_topology(layout, registration_topology(template_model(layout), params.subdivisions))
    report = run_stage(
        "arap_refine", layout, ArapRefineStep(layout, params, context.base.seed, context.base.threads),
        fingerprint(params, context.base.seed, context.computation), context.base.executor, items=items, skipped=skipped,
    )
    finish(context, report, arap_refine_metrics(layout, report, params.subdivisions))


if __name__ == "__main__":
    main()
