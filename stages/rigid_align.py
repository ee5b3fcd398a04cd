"""Stage ``rigid_align``: robust similarity from back-projected landmarks to the canonical frame."""
from __future__ import annotations

from nphm_core.frontend.config import RigidAlignParams
from nphm_core.frontend.metrics import rigid_align_metrics
from nphm_core.frontend.steps import RigidAlignStep
from nphm_core.pipeline.runner import fingerprint, run_stage
from stages._common import finish, stage_main, start

SECTIONS = {"rigid_align": RigidAlignParams}
"""The params sections this stage validates (besides ``base``)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("rigid_align", __doc__, SECTIONS, argv)
    params = context.sections["rigid_align"]
    report = run_stage(
        "rigid_align", context.layout, RigidAlignStep(context.layout, params),
        fingerprint(params, context.computation), context.base.executor, upstream="backproject",
    )
    finish(context, report, rigid_align_metrics(context.layout, report, params))


if __name__ == "__main__":
    main()
