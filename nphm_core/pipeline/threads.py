"""One thread count for every pool a computation runs on (``base.threads``).

Float sums split over threads add in another order for another thread count, so a result
repeats to the bit only for a fixed count; MKL, left to itself, even picks fewer threads
when the machine is busy (its "dynamic" mode), which made a training run under load end
on other weights. :func:`pin_threads` fixes torch's pool (which turns MKL's dynamic mode
off), numpy's BLAS and any OpenMP runtime already loaded, and sets the variables that
torch, when it is loaded later, and the processes this one starts (pool workers,
``torchrun``) read at their start.
"""

from __future__ import annotations

import logging
import os
import sys

import threadpoolctl

logger = logging.getLogger(__name__)

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def pin_threads(count: int) -> None:
    """Compute with ``count`` threads in this process and in those it starts from now on."""
    for name in THREAD_VARIABLES:
        os.environ[name] = str(count)
    os.environ["MKL_DYNAMIC"] = "FALSE"
    torch = sys.modules.get("torch")  # not imported here: a stage that needs no torch does not load it
    if torch is not None:
        torch.set_num_threads(count)  # also when it already is count: this turns MKL's dynamic mode off
    threadpoolctl.threadpool_limits(count)
    logger.debug("threads pinned to %d", count)


def pinned_threads() -> int | None:
    """The count :func:`pin_threads` last set in this process (or its launcher), None if none."""
    value = os.environ.get(THREAD_VARIABLES[0], "")
    return int(value) if value.isdigit() and int(value) > 0 else None
