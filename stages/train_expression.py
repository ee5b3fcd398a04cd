"""Stage ``train_expression``: the forward deformation network and per-scan expression
codes of a model (``--model nphm`` or ``--model npm``), its identity model frozen.

Run directly or under ``torchrun --nproc-per-node N -m stages.train_expression``.
"""

from __future__ import annotations

import logging

import torch

from nphm_core.atomic import write_json
from nphm_core.params import TrainExpressionParams
from nphm_core.runner import fingerprint
from nphm_core.train_expression import held_back_error_mm, train_expression_model
from nphm_core.train_identity import load_identity_model
from stages._common import start, training_session

logger = logging.getLogger("train_expression")


def main(argv: list[str] | None = None) -> None:
    context = start("train_expression", __doc__, {"train_expression": TrainExpressionParams}, argv, with_model=True)
    layout, params, model = context.layout, context.sections["train_expression"], context.model
    with training_session("train_expression", context) as distributed:
        identity = load_identity_model(layout, model, distributed.device)
        run = fingerprint(
            params, context.sections["model"].expression, context.base.seed, context.code, identity.fingerprint
        )
        network, codes, data, result = train_expression_model(
            layout, model, context.sections["model"].expression, params, identity, context.base.seed, distributed, run
        )
        if distributed.is_main:
            with torch.no_grad():
                features = identity.network.identity_features(identity.codes)
            metrics = {
                "model": model,
                "scans": len(data.scans),
                "steps": result.steps,
                "processes": distributed.world_size,
                "device": str(distributed.device),
                "final_loss": result.final_terms,
                "points_per_second": params.batch_scans
                * params.pairs
                * (result.steps - result.resumed_from)
                / result.seconds
                if result.seconds
                else None,
                **held_back_error_mm(network.eval(), codes.weight.detach(), features, data),
            }
            write_json(layout.metrics(layout.training_stage("expression", model)), metrics)
            logger.info("%s: held-back correspondence error %.3f mm", model, metrics["held_back_error_mm_mean"])


if __name__ == "__main__":
    main()
