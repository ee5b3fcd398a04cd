"""Stage ``train_pca``: the Global PCA and Local PCA baselines of the training registrations."""

from __future__ import annotations

from nphm_core.models.config import ModelParams, TrainPcaParams
from nphm_core.models.train_pca import fit_baselines
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.runner import read_report
from stages._common import stage_main, start

SECTIONS = {"train_pca": TrainPcaParams, "nphm": ModelParams}
"""The params sections this stage validates (besides ``base``)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("train_pca", __doc__, SECTIONS, argv)
    layout = context.layout
    subjects = [record.item_id for record in read_report(layout, "sample_sdf").records if record.ok]
    if not subjects:
        raise SystemExit("train_pca: no sampled training subject; see data/sample_sdf/report.json")
    layout.stage_dir("train_pca").mkdir(parents=True, exist_ok=True)  # declared even when no baseline fits
    summary = fit_baselines(layout, subjects, context.sections["train_pca"], context.sections["nphm"].identity)
    write_json(layout.metrics("train_pca"), summary)


if __name__ == "__main__":
    main()
