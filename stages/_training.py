"""The training stages' process session: one line and status 1 on a training error."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

from nphm_core.models.training import Distributed, TrainingError, close_distributed, init_distributed
from stages._common import StageContext


@contextlib.contextmanager
def training_session(stage: str, context: StageContext) -> Iterator[Distributed]:
    """This process's place in a (possibly ``torchrun``) training run on ``base.device``.

    A :class:`~nphm_core.models.training.TrainingError` ends the stage with its one line on
    stderr and status 1; the process group is closed either way.
    """
    distributed = init_distributed(context.base.device)
    try:
        yield distributed
    except TrainingError as error:
        print(f"{stage}: {error}", file=sys.stderr)
        raise SystemExit(1) from None
    finally:
        close_distributed()
