"""Stage ``render``: a frontal view of each scan (RGB, depth, camera JSON, preview)."""
from __future__ import annotations

from nphm_core.frontend.steps import RenderStep
from nphm_core.pipeline.runner import fingerprint, run_stage
from nphm_core.pipeline.stage_metrics import basic_metrics
from nphm_core.scans.render import RenderParams
from stages._common import finish, stage_main, start

SECTIONS = {"render": RenderParams}
"""The params sections this stage validates (besides ``base``)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("render", __doc__, SECTIONS, argv)
    params = context.sections["render"]
    report = run_stage(
        "render", context.layout, RenderStep(context.layout, params),
        fingerprint(params, context.computation), context.base.executor, upstream="acquire",
    )
    finish(context, report, basic_metrics(report))


if __name__ == "__main__":
    main()
