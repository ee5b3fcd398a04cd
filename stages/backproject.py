"""Stage ``backproject``: each 2D landmark to a 3D point on the scan by ray casting."""
from __future__ import annotations

from nphm_core.frontend import BackprojectStep
from nphm_core.metrics import backproject_metrics
from nphm_core.params import BackprojectParams, DataParams
from nphm_core.runner import fingerprint, run_stage
from stages._common import finish, start


def main(argv: list[str] | None = None) -> None:
    context = start("backproject", __doc__, {"backproject": BackprojectParams, "data": DataParams}, argv)
    params, units = context.sections["backproject"], context.sections["data"].scan_units
    report = run_stage(
        "backproject", context.layout, BackprojectStep(context.layout, params, units),
        fingerprint(params, units, context.code), context.base.executor, upstream="landmarks",
    )
    finish(context, report, backproject_metrics(context.layout, report))


if __name__ == "__main__":
    main()
