"""Stage ``landmarks``: 2D face landmarks on each render (MediaPipe or dlib), as iBUG-68."""
from __future__ import annotations

from nphm_core.frontend import LandmarkStep
from nphm_core.metrics import landmark_metrics
from nphm_core.params import LandmarksParams
from nphm_core.runner import fingerprint, run_stage
from stages._common import finish, start


def main(argv: list[str] | None = None) -> None:
    context = start("landmarks", __doc__, {"landmarks": LandmarksParams}, argv)
    params = context.sections["landmarks"]
    report = run_stage(
        "landmarks", context.layout, LandmarkStep(context.layout, params.detector, params.min_confidence),
        fingerprint(params, context.code), context.base.executor, upstream="render",
    )
    finish(context, report, landmark_metrics(report))


if __name__ == "__main__":
    main()
