"""Reading a file someone else made without letting it block or flood the reader.

A name that should be a data file can be a FIFO (an open blocks until someone writes), a
device (``/dev/zero`` reads forever), a folder or a link to any of them; a regular file
can be far larger than what it claims to be. :func:`read_regular_file` reads a file only
when it is, after links, a regular file no larger than a limit, and says in one line what
it is otherwise.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

_KINDS = (
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
)


def file_kind(mode: int) -> str:
    """What a ``st_mode`` says a path is, in words (``a FIFO``, ``a folder``, ...)."""
    return next((name for test, name in _KINDS if test(mode)), "not a file")


def read_regular_file(path: Path, limit: int) -> bytes:
    """The bytes of ``path``, a regular file (links followed) of at most ``limit`` bytes.

    Raises:
        FileNotFoundError: nothing there (or a broken link).
        ValueError: it is something else than a regular file, or larger than ``limit``
            (one line, without the path: the caller names the file).
    """
    info = os.stat(path)
    if not stat.S_ISREG(info.st_mode):
        raise ValueError(f"is {file_kind(info.st_mode)}, not a regular file")
    if info.st_size > limit:
        raise ValueError(f"is {info.st_size} bytes, more than the {limit} allowed")
    # O_NONBLOCK: should the entry be swapped for a FIFO after the check, the open does not block
    descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    with open(descriptor, "rb") as handle:
        if not stat.S_ISREG(os.fstat(descriptor).st_mode):
            raise ValueError("stopped being a regular file while being opened")
        data = handle.read(limit + 1)
    if len(data) > limit:
        raise ValueError(f"grew past the {limit} bytes allowed while being read")
    return data
