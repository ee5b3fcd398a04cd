"""The training stages' process session: one line and status 1 on a training error, one
run at a time on a model's training folder, and no trainer outliving its launcher."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from nphm_core.models.training import Distributed, TrainingError, close_distributed, init_distributed
from nphm_core.pipeline.process import FolderBusy, end_with_parent, hold_folder
from stages._common import StageContext


@contextlib.contextmanager
def training_session(stage: str, context: StageContext, folder: Path) -> Iterator[Distributed]:
    """This process's place in a (possibly ``torchrun``) training run on ``base.device``.

    Under ``torchrun`` the process ends when ``torchrun`` does (it starts workers in their
    own sessions, so they would otherwise train on). The first process holds ``folder``
    (the model's checkpoint folder) for the run, so a second run on it stops at once. A
    :class:`~nphm_core.models.training.TrainingError`, or a folder another run holds, ends
    the stage with its one line on stderr and status 1; the process group is closed either way.
    """
    if "TORCHELASTIC_RUN_ID" in os.environ:
        end_with_parent()
    with contextlib.ExitStack() as stack:
        try:
            if int(os.environ.get("RANK", "0")) == 0:
                stack.enter_context(hold_folder(folder))
            distributed = init_distributed(context.base.device)
        except (TrainingError, FolderBusy) as error:
            print(f"{stage}: {error}", file=sys.stderr)
            raise SystemExit(1) from None
        try:
            yield distributed
        except TrainingError as error:
            print(f"{stage}: {error}", file=sys.stderr)
            raise SystemExit(1) from None
        finally:
            close_distributed()
