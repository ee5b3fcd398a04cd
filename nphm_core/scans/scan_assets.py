"""The files a scan file names besides itself, checked before any reader opens them.

An OBJ names its material libraries (``mtllib``) and they name their images (``map_Kd``
and the other ``map_*`` keys); a PLY names its texture image in a ``comment TextureFile``
header line. The mesh readers open those names as given, relative to the scan's folder or
absolute: a name that is a FIFO blocks the read forever, ``/dev/zero`` is read until memory
runs out, and ``../../elsewhere`` reads outside the scans. For a scan someone else made,
:func:`check_scan_assets` refuses each of those before the scan is read, in one line
naming the file. A name that does not exist is left to the reader, which warns and reads
the scan without colour.
"""

from __future__ import annotations

import mmap
import re
import stat
from pathlib import Path

import PIL.Image

from nphm_core.pipeline.errors import ScanError, one_line
from nphm_core.scans.scan_io import ply_texture_names

MAX_ASSET_BYTES = 1 << 30
"""The largest material library or texture image a scan may name (1 GiB)."""

_MTLLIB = re.compile(rb"^[ \t]*mtllib[ \t]+([^\r\n]+)", re.MULTILINE)
_MAP = re.compile(r"^\s*(map_\w+|bump|disp|decal|refl|norm)\s+(.+?)\s*$", re.MULTILINE | re.IGNORECASE)


def check_scan_assets(scan_path: Path, root: Path) -> None:
    """Refuse ``scan_path`` if a file it names (material library, texture image) is not a
    regular file, lies outside ``root``, or is too large.

    Args:
        scan_path: a ``.ply`` or ``.obj`` scan file (already known to be a regular file).
        root: the folder every named file must lie in (after links are followed), e.g. the
            folder source's ``data.root``.

    Raises:
        ScanError: one line naming the scan, the named file and what is wrong with it.
    """
    suffix = scan_path.suffix.lower()
    if scan_path.stat().st_size == 0:  # names nothing (and cannot be mapped); the reader reports it
        return
    if suffix == ".obj":
        for library in _names(_MTLLIB, scan_path):
            found = _checked(scan_path, library, root)
            if found is None:
                continue
            for image in _material_images(found):
                _checked_image(scan_path, _checked(scan_path, image, root, found.parent))
    elif suffix == ".ply":
        for image in ply_texture_names(scan_path):
            _checked_image(scan_path, _checked(scan_path, image, root))


def _names(pattern: re.Pattern[bytes], path: Path) -> list[str]:
    """The names ``pattern`` captures in ``path``, searched through a memory map (an OBJ
    of 1.5M vertices is ~100 MB: read whole, it would be copied into memory)."""
    with open(path, "rb") as handle, mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as data:
        return [found.group(1).decode("utf-8", errors="replace").strip() for found in pattern.finditer(data)]


def _material_images(library: Path) -> list[str]:
    """The image names of a material library's ``map_*`` (and bump, disp, ...) lines; the
    last word is taken too, since a line may carry options (``map_Kd -s 1 1 1 skin.png``)."""
    text = library.read_text(encoding="utf-8", errors="replace")
    names = []
    for found in _MAP.finditer(text):
        value = found.group(2)
        names += [value] if " " not in value else [value, value.split()[-1]]
    return names


def _checked(scan_path: Path, name: str, root: Path, folder: Path | None = None) -> Path | None:
    """The file ``name`` (relative to ``folder``, default the scan's) that a reader would
    open, checked; None when there is none (the reader then warns)."""
    folder = folder or scan_path.parent
    # what trimesh's file resolver tries: the name as given, then its last part in the folder
    candidates = [folder / name, folder / Path(name).name]
    path = next((candidate for candidate in candidates if candidate.exists() or candidate.is_symlink()), None)
    if path is None:
        return None
    where = f"{scan_path}: names {name!r}"
    resolved = path.resolve()
    if not resolved.is_relative_to(root.resolve()):
        raise ScanError(f"{where}, which lies outside {root} (at {resolved}); refused")
    try:
        info = resolved.stat()
    except FileNotFoundError:  # a broken link inside the root: the reader warns
        return None
    if not stat.S_ISREG(info.st_mode):
        raise ScanError(f"{where}, which is not a regular file (a FIFO, device or socket); refused")
    if info.st_size > MAX_ASSET_BYTES:
        raise ScanError(f"{where}, a file of {info.st_size} bytes (at most {MAX_ASSET_BYTES}); refused")
    return resolved


def _checked_image(scan_path: Path, image: Path | None) -> None:
    """Refuse a texture image too large to decode (PIL's decompression-bomb limit, from its
    header alone), naming it; an unreadable image is left to the reader (it warns)."""
    if image is None:
        return
    try:
        with PIL.Image.open(image):
            pass
    except PIL.Image.DecompressionBombError as error:
        raise ScanError(f"{scan_path}: texture image {image} is too large to decode ({one_line(error)}); refused") from None
    except (OSError, ValueError):
        return
