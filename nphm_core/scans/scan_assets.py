"""The files a scan file names besides itself, read only when they are safe to read.

An OBJ names its material libraries (``mtllib``) and they name their images (``map_Kd``);
a PLY names its texture image in a ``comment TextureFile`` header line. A name is taken
as given, relative to the scan's folder or absolute, then as its last part in that folder
(what trimesh's file resolver does). For a scan someone else made, a name that is a FIFO
would block the read forever, ``/dev/zero`` would be read until memory runs out, and
``../../elsewhere`` reads outside the scans. :func:`read_scan_asset` is the one way the
scan readers open such a file: it refuses each of those in one line naming the scan and
the name, before opening anything. The OBJ reader asks it for exactly the names trimesh
found (after trimesh's own parsing of the file: its encoding, continuation lines, a
``mtllib`` anywhere in a line), so no name escapes the check by being spelled oddly. A
name that does not exist is not an error here: the reader warns and reads the scan
without colour.
"""

from __future__ import annotations

import io
import os
import stat
from pathlib import Path

import PIL.Image

from nphm_core.pipeline.errors import ScanError, one_line

MAX_ASSET_BYTES = 1 << 30
"""The largest material library or texture image a scan may name (1 GiB)."""

MATERIAL_SUFFIX = ".mtl"


def read_scan_asset(scan_path: Path, name: str, folder: Path, root: Path) -> bytes | None:
    """The bytes of the file ``name`` that ``scan_path`` names, or None when there is none.

    Args:
        scan_path: the scan file, named in errors.
        name: the name as the scan (or its material library) gives it.
        folder: the folder a relative name is taken in (the scan's).
        root: the folder every named file must lie in after links are followed (the folder
            source's ``data.root``, or the scan's own folder).

    Raises:
        ScanError: the named file lies outside ``root``, is not a regular file, is larger
            than :data:`MAX_ASSET_BYTES`, or is an image too large to decode (PIL's
            decompression-bomb limit, from its header alone).
    """
    name = name.strip()
    candidates = [folder / name, folder / Path(name).name]
    path = next((candidate for candidate in candidates if candidate.exists() or candidate.is_symlink()), None)
    if path is None:
        return None
    where = f"{scan_path}: names {one_line(repr(name))}"
    resolved = path.resolve()
    if not resolved.is_relative_to(root.resolve()):
        raise ScanError(f"{where}, which lies outside {root} (at {one_line(resolved)}); refused")
    try:
        info = resolved.stat()
    except FileNotFoundError:  # a broken link inside the root: the reader warns
        return None
    if not stat.S_ISREG(info.st_mode):
        raise ScanError(f"{where}, which is {_kind(info.st_mode)}, not a regular file; refused")
    if info.st_size > MAX_ASSET_BYTES:
        raise ScanError(f"{where}, a file of {info.st_size} bytes (at most {MAX_ASSET_BYTES}); refused")
    # O_NONBLOCK: should the entry turn into a FIFO after the check, the open does not block
    descriptor = os.open(resolved, os.O_RDONLY | os.O_NONBLOCK)
    with open(descriptor, "rb") as handle:
        if not stat.S_ISREG(os.fstat(descriptor).st_mode):
            raise ScanError(f"{where}, which stopped being a regular file while being read; refused")
        data = handle.read(MAX_ASSET_BYTES + 1)
    if len(data) > MAX_ASSET_BYTES:
        raise ScanError(f"{where}, which grew past {MAX_ASSET_BYTES} bytes while being read; refused")
    if resolved.suffix.lower() != MATERIAL_SUFFIX:
        _refuse_decompression_bomb(scan_path, resolved, data)
    return data


def _refuse_decompression_bomb(scan_path: Path, image: Path, data: bytes) -> None:
    """Refuse an image PIL will not decode for its size (its header alone is read); data
    that is no image at all is left to the reader, which warns."""
    try:
        with PIL.Image.open(io.BytesIO(data)):
            pass
    except PIL.Image.DecompressionBombError as error:
        raise ScanError(f"{scan_path}: texture image {image} is too large to decode ({one_line(error)}); refused") from None
    except (OSError, ValueError):
        return


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device")):
        if test(mode):
            return name
    return "not a file"
