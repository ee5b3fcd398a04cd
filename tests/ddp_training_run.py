"""Run a few identity-training steps on the sphere project (argv[1]) under torchrun and
write rank 0's loss curve to argv[2]; used by test_training."""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import torch
from toy_training import RADII, identity_trainer

from nphm_core.models.training import close_distributed, init_distributed
from nphm_core.pipeline.layout import Layout, SubjectId


def main() -> None:
    torch.set_num_threads(1)
    root, out = Path(sys.argv[1]), Path(sys.argv[2])
    context = init_distributed("cpu")
    subjects = [SubjectId(f"{i:03d}") for i in range(len(RADII))]
    with tempfile.TemporaryDirectory() as work:
        trainer, objective, _ = identity_trainer(
            Layout(root), subjects, Path(work), steps=6, context=context, batch=4, checkpoint_every=100
        )
        result = trainer.run(objective)
    if context.is_main:
        out.write_text(json.dumps([entry["total"] for entry in result.history]))
    close_distributed()


if __name__ == "__main__":
    main()
