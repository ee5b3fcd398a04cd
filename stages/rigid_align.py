"""Stage ``rigid_align``: robust similarity from back-projected landmarks to the canonical frame."""
from __future__ import annotations

from nphm_core.frontend import RigidAlignStep
from nphm_core.metrics import rigid_align_metrics
from nphm_core.params import DataParams, RigidAlignParams
from nphm_core.runner import fingerprint, run_stage
from stages._common import finish, start


def main(argv: list[str] | None = None) -> None:
    context = start("rigid_align", __doc__, {"rigid_align": RigidAlignParams, "data": DataParams}, argv)
    params, units = context.sections["rigid_align"], context.sections["data"].scan_units
    report = run_stage(
        "rigid_align", context.layout, RigidAlignStep(context.layout, params, units),
        fingerprint(params, units, context.code), context.base.executor, upstream="backproject",
    )
    finish(context, report, rigid_align_metrics(context.layout, report))


if __name__ == "__main__":
    main()
