"""Stage ``train_expression``: the deformation network and per-scan expression codes of a
model (``--model nphm`` or ``--model npm``: forward; ``--model imface``: backward, into
NPM's identity), its identity model frozen.

Run directly or under ``torchrun --nproc-per-node N -m stages.train_expression``.
"""

from __future__ import annotations

import logging

from nphm_core.models.config import (
    BACKWARD_MODELS,
    EXPRESSION_MODEL_SECTIONS,
    TrainExpressionParams,
    identity_model_name,
)
from nphm_core.models.identity_model import load_identity_model
from nphm_core.models.train_expression import expression_training_metrics, train_expression_model
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.runner import fingerprint
from stages._common import stage_main, start
from stages._training import training_session

logger = logging.getLogger("train_expression")


SECTIONS = {"train_expression": TrainExpressionParams}
"""The params sections this stage validates (besides ``base`` and the ``--model`` one)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("train_expression", __doc__, SECTIONS, argv, model_sections=EXPRESSION_MODEL_SECTIONS)
    layout, params, model = context.layout, context.sections["train_expression"], context.model
    with training_session("train_expression", context, layout.training_dir("expression", model)) as distributed:
        identity = load_identity_model(layout, identity_model_name(model), distributed.device)
        run_params = params.result_dump(run_identity=True)
        if model not in BACKWARD_MODELS:
            del run_params["backward"]  # a forward model does not read it
        run = fingerprint(
            run_params, context.sections["model"].expression, context.base.seed, context.computation, identity.fingerprint
        )
        network, codes, data, result = train_expression_model(
            layout, model, context.sections["model"].expression, params, identity, context.base.seed, distributed, run
        )
        if distributed.is_main:
            metrics = expression_training_metrics(model, network, codes.weight.detach(), identity, data, params, result, distributed)
            write_json(layout.metrics(layout.training_stage("expression", model)), metrics)
            logger.info("%s: held-back correspondence error %.3f mm", model, metrics["held_back_error_mm_mean"])


if __name__ == "__main__":
    main()
