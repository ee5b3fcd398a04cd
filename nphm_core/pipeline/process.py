"""One process tree per run: a process ends with the launcher that started it, a stop
signal ends a run with one line, and one run at a time holds a folder it writes.

DVC runs a stage as its child and, killed, leaves it running; ``torchrun`` starts its
workers in sessions of their own, so a killed ``torchrun`` would leave its trainer running
on, racing the next run on the same checkpoint. :func:`end_with_parent` ties a process's
life to its launcher's; :func:`stop_on_signals` turns SIGTERM and SIGINT into
:class:`Stopped`, which item code does not catch; :func:`hold_folder` makes a second run on
the same folder stop with one line instead of writing alongside the first.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import logging
import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

logger = logging.getLogger(__name__)

PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal this process gets when its parent thread exits."""


class FolderBusy(Exception):
    """Another live process holds the folder."""


class Stopped(BaseException):
    """SIGTERM or SIGINT arrived. A ``BaseException``, like ``KeyboardInterrupt``, so that
    the ``except Exception`` that keeps one bad item from stopping a run lets it through."""

    def __init__(self, signal_number: int) -> None:
        super().__init__(signal_number)
        self.signal_number = signal_number

    @property
    def name(self) -> str:
        return signal.Signals(self.signal_number).name


def stop_on_signals() -> None:
    """Raise :class:`Stopped` in the main thread on SIGTERM and SIGINT."""

    def stop(signal_number: int, frame: object) -> None:
        raise Stopped(signal_number)

    for signal_number in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signal_number, stop)


def start_pool_worker() -> None:
    """Initialiser of a worker process of a pool: it leaves stopping to its launcher
    (Ctrl-C reaches the whole foreground group, and the launcher stops once, in one line)
    and ends when the launcher does, with whatever item it was computing."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    end_with_parent()


def end_with_parent(signal_number: int = signal.SIGTERM) -> bool:
    """Have the kernel send this process ``signal_number`` when its parent dies (Linux).

    Returns whether it is armed; elsewhere, or where prctl is refused, the process runs
    as before (logged). A parent already gone (the process was adopted) ends it now.
    """
    if not sys.platform.startswith("linux"):
        logger.debug("end_with_parent: not on Linux; a killed launcher leaves this process running")
        return False
    parent = os.getppid()
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(signal_number), 0, 0, 0) != 0:
        logger.debug("end_with_parent: prctl refused (%s)", os.strerror(ctypes.get_errno()))
        return False
    if parent == 1 or os.getppid() != parent:
        os.kill(os.getpid(), signal_number)
    return True


@contextlib.contextmanager
def hold_folder(folder: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``folder`` (created if missing) for the block.

    The lock is the kernel's (flock on the folder itself, so no file appears among the
    artifacts) and ends with the process, however it ends: a killed run never leaves a
    stale lock behind.

    Raises:
        FolderBusy: another process holds it.
    """
    folder.mkdir(parents=True, exist_ok=True)
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            if error.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise FolderBusy(f"{folder}: another run is writing here; wait for it to end or stop it") from None
            raise
        yield
    finally:
        os.close(descriptor)
