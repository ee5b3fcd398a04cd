"""Train the sphere project (argv[1]) for a few steps with argv[3] threads pinned, writing
the checkpoint and the DVCLive log under argv[2]; used by test_training."""

from __future__ import annotations

import sys
from pathlib import Path

from toy_training import RADII, identity_trainer

from nphm_core.pipeline.layout import Layout, SubjectId
from nphm_core.pipeline.threads import pin_threads


def main() -> None:
    root, out, threads = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    pin_threads(threads)
    subjects = [SubjectId(f"{i:03d}") for i in range(len(RADII))]
    trainer, objective, _ = identity_trainer(Layout(root), subjects, out, steps=12, batch=4, checkpoint_every=6)
    trainer.run(objective)


if __name__ == "__main__":
    main()
