"""Stage ``backproject``: each 2D landmark to a 3D point on the scan by ray casting, moved by the
landmarks stage's calibration onto the template's landmark convention."""
from __future__ import annotations

from nphm_core.frontend.config import BackprojectParams
from nphm_core.frontend.metrics import backproject_metrics
from nphm_core.frontend.steps import BackprojectStep, read_landmark_calibration
from nphm_core.pipeline.runner import fingerprint, run_stage
from nphm_core.sources.config import DataParams
from stages._common import finish, stage_main, start

SECTIONS = {"backproject": BackprojectParams, "data": DataParams}
"""The params sections this stage validates (besides ``base``)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("backproject", __doc__, SECTIONS, argv)
    params, units = context.sections["backproject"], context.sections["data"].scan_units
    calibration = read_landmark_calibration(context.layout)
    report = run_stage(
        "backproject", context.layout, BackprojectStep(context.layout, params, units, calibration),
        fingerprint(params, units, calibration.to_json(), context.computation), context.base.executor, upstream="landmarks",
    )
    finish(context, report, backproject_metrics(context.layout, report))


if __name__ == "__main__":
    main()
