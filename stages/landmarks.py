"""Stage ``landmarks``: 2D face landmarks on each render (MediaPipe or dlib), as iBUG-68, and the
detector's offsets from the template's own landmarks, measured on the template's heads."""
from __future__ import annotations

from nphm_core.frontend.config import LandmarksParams
from nphm_core.frontend.metrics import landmark_metrics
from nphm_core.frontend.steps import LandmarkStep, write_landmark_calibration
from nphm_core.pipeline.runner import fingerprint, run_stage
from nphm_core.scans.render import RenderParams
from stages._common import finish, stage_main, start

SECTIONS = {"landmarks": LandmarksParams, "render": RenderParams}
"""The params sections this stage validates (besides ``base``)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("landmarks", __doc__, SECTIONS, argv)
    params, render = context.sections["landmarks"], context.sections["render"]
    report = run_stage(
        "landmarks", context.layout, LandmarkStep(context.layout, params, render),
        fingerprint(params, render, context.computation), context.base.executor, upstream="render",
    )
    # After the scans: the detector must not start in this process before the runner forks
    # its workers (MediaPipe's threads do not survive a fork).
    write_landmark_calibration(context.layout, params, render, context.base.seed, context.computation)
    finish(context, report, landmark_metrics(report))


if __name__ == "__main__":
    main()
