"""Atomic artifact writes: write to a temporary file in the target folder, then rename.

A killed stage therefore leaves either the previous complete file or none, never a
half-written artifact that looks whole (``os.replace`` is atomic on POSIX within one
file system).
"""
from __future__ import annotations

import contextlib
import contextvars
import errno
import json
import os
import shutil
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from nphm_core.pipeline.errors import WriteError, one_line

_WRITTEN: contextvars.ContextVar[list[Path] | None] = contextvars.ContextVar("written", default=None)


@contextlib.contextmanager
def recording_writes() -> Iterator[list[Path]]:
    """Collect the path of every artifact the atomic writes inside the block produce (the
    runner records them as an item's outputs, and reuses the item only while they last)."""
    written: list[Path] = []
    token = _WRITTEN.set(written)
    try:
        yield written
    finally:
        _WRITTEN.reset(token)


@contextlib.contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` on success.

    The temporary name keeps the suffix so that writers that pick a format from the
    extension (trimesh, OpenCV, numpy) still do the right thing. The file gets the mode a
    plain ``open`` would give (0666 less the umask), so the other users of a shared file
    system can read the artifacts.

    Raises:
        WriteError: the folder or file cannot be written (one line naming ``path``: disk
            full, permission denied, ...).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
        os.fchmod(fd, _file_mode())
        os.close(fd)
    except OSError as error:
        raise WriteError(_write_failure(path, error)) from None
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, path)
        collector = _WRITTEN.get()
        if collector is not None:
            collector.append(path)
    except WriteError:
        raise
    except (OSError, RuntimeError) as error:
        # Writers report a full disk in their own ways (torch: RuntimeError); name the file.
        if isinstance(error, RuntimeError) and not _disk_full(path.parent):
            raise
        raise WriteError(_write_failure(path, error)) from None
    finally:
        if tmp.exists():
            tmp.unlink()


TEMPORARY_PATTERN = ".*.tmp*"
"""The names :func:`atomic_path` gives its temporary files (``.<stem>.<random>.tmp<suffix>``)."""


def remove_leftovers(folder: Path) -> int:
    """Delete the temporary files a killed writer left under ``folder`` (a process ended
    by a signal runs no ``finally``); call it only while no writer can be running there.
    Returns how many went."""
    leftovers = [path for path in Path(folder).rglob(TEMPORARY_PATTERN) if path.is_file() and not path.is_symlink()]
    for path in leftovers:
        path.unlink()
    return len(leftovers)


def _file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _disk_full(folder: Path) -> bool:
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return shutil.disk_usage(folder).free < 1 << 20


def _write_failure(path: Path, error: BaseException) -> str:
    code = getattr(error, "errno", None)
    if code == errno.ENOSPC or _disk_full(path.parent):
        why = "disk full"
    elif code in (errno.EACCES, errno.EPERM):
        why = "permission denied"
    elif code == errno.EROFS:
        why = "read-only file system"
    else:
        why = one_line(getattr(error, "strerror", None) or error)
    return f"{path}: cannot write ({why})"


def write_json(path: Path | str, data: Any) -> None:
    """Write ``data`` as indented JSON (numpy scalars and arrays converted)."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=_to_builtin) + "\n")


ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
"""The date every archive member is written with: ``np.savez`` stamps members with the
time of writing, so equal arrays would give other bytes (and other DVC hashes) each run."""


def write_npz(path: Path | str, **arrays: np.ndarray) -> None:
    """Write a compressed ``.npz`` archive that ``np.load`` reads; equal arrays give equal
    bytes (members in the given order, each dated :data:`ZIP_EPOCH`)."""
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            for name, array in arrays.items():
                member = zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_EPOCH)
                member.compress_type = zipfile.ZIP_DEFLATED
                with archive.open(member, "w", force_zip64=True) as handle:
                    np.lib.format.write_array(handle, np.asanyarray(array), allow_pickle=False)


def write_torch(path: Path | str, state: Any) -> None:
    """Write a ``torch.save`` file; equal tensors give equal bytes (saved through a file
    handle, so the archive's inner folder is not named after the random temporary file)."""
    import torch  # here: most stages never write one

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            torch.save(state, handle)


def write_npy(path: Path | str, array: np.ndarray) -> None:
    """Write an uncompressed ``.npy`` (memory-mappable: readers take random rows)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.save(handle, array)


def write_bytes(path: Path | str, payload: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(payload)


def _to_builtin(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot serialise {type(value).__name__} to JSON")
