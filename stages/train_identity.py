"""Stage ``train_identity``: auto-decoder training of an identity SDF model on the
training subjects' samples (``--model nphm`` or ``--model npm``).

Run directly or under ``torchrun --nproc-per-node N -m stages.train_identity``; the
global batch is split among the processes. A killed run resumes from its checkpoint.
"""

from __future__ import annotations

import logging
import sys

from nphm_core.models.config import MODEL_SECTIONS, TrainIdentityParams
from nphm_core.models.identity_report import TrainedIdentity, identity_training_metrics, write_previews
from nphm_core.models.train_identity import train_identity_model
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.runner import fingerprint, read_report
from stages._common import stage_main, start
from stages._training import training_session

logger = logging.getLogger("train_identity")


SECTIONS = {"train_identity": TrainIdentityParams}
"""The params sections this stage validates (besides ``base`` and the ``--model`` one)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("train_identity", __doc__, SECTIONS, argv, model_sections=MODEL_SECTIONS)
    layout, params, model = context.layout, context.sections["train_identity"], context.model
    records = [record for record in read_report(layout, "sample_sdf").records if record.ok]
    if not records:
        print("train_identity: no sampled training subject; see data/sample_sdf/report.json", file=sys.stderr)
        raise SystemExit(1)
    run = fingerprint(
        params.result_dump(run_identity=True), context.sections["model"].identity, context.base.seed, context.computation, [r.fingerprint for r in records]
    )
    with training_session("train_identity", context, layout.training_dir("identity", model)) as distributed:
        network, codes, data, result = train_identity_model(
            layout,
            model,
            context.sections["model"].identity,
            params,
            context.base.seed,
            distributed,
            [r.item_id for r in records],
            run,
        )
        if distributed.is_main:
            trained = TrainedIdentity(layout, model, network, codes.weight.detach(), data, params, context.base.seed)
            metrics = identity_training_metrics(trained, result, distributed)
            write_previews(trained)
            write_json(layout.metrics(layout.training_stage("identity", model)), metrics)
            logger.info(
                "%s: chamfer head %.3f mm (global PCA %.3f mm)",
                model,
                metrics[model]["head"]["chamfer_l1_mm"],
                metrics["global_pca"]["head"]["chamfer_l1_mm"],
            )


if __name__ == "__main__":
    main()
