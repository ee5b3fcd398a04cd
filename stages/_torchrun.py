"""``torchrun`` as the training stages run it: it ends when the ``dvc`` that started it
ends (its trainers end with it), and a stop signal ends it with one line instead of
torch's traceback.

    python -m stages._torchrun --standalone --nproc-per-node=N -m stages.train_identity --model nphm

takes ``torchrun``'s own arguments.
"""

from __future__ import annotations

import sys

from torch.distributed.elastic.multiprocessing.api import SignalException
from torch.distributed.run import main as torchrun

from nphm_core.pipeline.process import end_with_parent


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    trainer = " ".join(argv[argv.index("-m") + 1 :]) if "-m" in argv else "training"
    end_with_parent()
    try:
        torchrun(argv)
    except SignalException as stop:
        # torchrun has stopped its trainers by now; the last checkpoint is what resumes.
        print(f"{trainer}: stopped by {stop.sigval.name}; the next run resumes from the last checkpoint", file=sys.stderr)
        raise SystemExit(128 + int(stop.sigval)) from None


if __name__ == "__main__":
    main()
