"""Stage ``render``: a frontal view of each scan (RGB, depth, camera JSON, preview)."""
from __future__ import annotations

from nphm_core.frontend import RenderStep
from nphm_core.metrics import basic_metrics
from nphm_core.params import RenderParams
from nphm_core.runner import fingerprint, run_stage
from stages._common import finish, start


def main(argv: list[str] | None = None) -> None:
    context = start("render", __doc__, {"render": RenderParams}, argv)
    params = context.sections["render"]
    report = run_stage(
        "render", context.layout, RenderStep(context.layout, params),
        fingerprint(params, context.code), context.base.executor, upstream="acquire",
    )
    finish(context, report, basic_metrics(report))


if __name__ == "__main__":
    main()
