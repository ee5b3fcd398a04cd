"""The folder source's listing, checked: what DVC tracks in place of the folder itself.

DVC hashes a folder dependency by reading every file under it, following links: a link to
``/dev/zero`` never ends, a FIFO blocks until someone writes to it, a link loop ends DVC
with a traceback. So ``acquire`` declares the manifest of the folder, written by a fast
stage that looks at each entry's type before opening it: regular files and folders are
listed (a file with its size and SHA-256), links that stay inside the folder are listed
as links (their targets are listed where they are), and everything else is refused with
one line. A file's hash is reused while its device, inode, size and modification time
are unchanged, so a run over thousands of scans reads only what changed.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import os
import stat
from collections.abc import Iterable
from pathlib import Path
from typing import TypeVar

from nphm_core.pipeline.atomic import write_json

logger = logging.getLogger(__name__)

T = TypeVar("T")


@dataclasses.dataclass
class FolderManifest:
    """A folder of scans as listed, all paths relative to it and ``/``-separated.

    Attributes:
        folders: every folder (links to folders inside it included).
        files: regular file -> ``{"size": bytes, "sha256": hex}``.
        links: link -> the entry it resolves to, inside the folder.
        refused: entry -> why it is not read (a device, a FIFO, a socket, a link out of
            the folder, a link that loops or points nowhere, an unreadable file).
    """

    folders: list[str]
    files: dict[str, dict]
    links: dict[str, str]
    refused: dict[str, str]

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> FolderManifest:
        return cls(list(data["folders"]), dict(data["files"]), dict(data["links"]), dict(data["refused"]))

    @classmethod
    def load(cls, path: Path) -> FolderManifest:
        return cls.from_json(json.loads(Path(path).read_text()))

    def resolve(self, path: str) -> str:
        """``path`` with every link along it replaced by its target: where it really is."""
        real = ""
        for part in path.split("/"):
            real = f"{real}/{part}" if real else part
            real = self.links.get(real, real)
            real = "" if real == "." else real  # a link to the root itself
        return real

    def subfolders(self, folder: str) -> list[str]:
        """The names of the folders (and links to folders) directly in ``folder``, through links."""
        return sorted(self._folders_by_folder.get(self.resolve(folder), ()))

    def content(self, folder: str) -> str:
        """A hash of the names, sizes and hashes of the files in ``folder`` and the folders
        under it (through links, each real folder once; links to files by their targets'
        content), so a scan or a texture replaced under the same name reads as new."""
        digest = hashlib.sha256()
        pending, seen = [("", folder)], set()
        while pending:
            prefix, current = pending.pop()
            real = self.resolve(current)
            if real in seen:
                continue
            seen.add(real)
            for name, entry in sorted(self._files_by_folder.get(real, {}).items()):
                digest.update(f"{prefix}{name}:{entry['size']}:{entry['sha256']}:".encode())
            pending += [(f"{prefix}{name}/", f"{current}/{name}") for name in reversed(self.subfolders(current))]
        return digest.hexdigest()[:16]

    def scan_content(self, folder: str) -> str:
        """:meth:`content` of a scan's ``folder`` with the files directly in the folder
        above it: a subject's scans may share a texture there (``../skin.png``)."""
        parent = self.resolve(folder).rpartition("/")[0]
        digest = hashlib.sha256(self.content(folder).encode())
        for name, entry in sorted(self._files_by_folder.get(parent, {}).items()):
            digest.update(f"../{name}:{entry['size']}:{entry['sha256']}:".encode())
        return digest.hexdigest()[:16]

    def has_file(self, path: str) -> bool:
        """Whether ``path`` (through links) is a listed regular file."""
        return self.resolve(path) in self.files

    def refused_in(self, folder: str) -> dict[str, str]:
        """The refused entries directly in ``folder`` (through links): name -> why."""
        return dict(self._refused_by_folder.get(self.resolve(folder), {}))

    @functools.cached_property
    def _files_by_folder(self) -> dict[str, dict[str, dict]]:
        """folder -> {name: file entry} of the files and links to files directly in it,
        built once: a listing of thousands of scan folders is looked up once per scan."""
        entries = ((path, self.files.get(self.links.get(path, path))) for path in [*self.files, *self.links])
        return _by_folder((path, entry) for path, entry in entries if entry is not None)

    @functools.cached_property
    def _folders_by_folder(self) -> dict[str, dict[str, str]]:
        return _by_folder((path, path) for path in self.folders)

    @functools.cached_property
    def _refused_by_folder(self) -> dict[str, dict[str, str]]:
        return _by_folder(self.refused.items())


def _by_folder(entries: Iterable[tuple[str, T]]) -> dict[str, dict[str, T]]:
    """``(relative path, value)`` pairs grouped as folder -> {name: value}."""
    grouped: dict[str, dict[str, T]] = {}
    for path, value in entries:
        folder, _, name = path.rpartition("/")
        grouped.setdefault(folder, {})[name] = value
    return grouped


def list_folder(root: Path, known_hashes: dict[str, str]) -> tuple[FolderManifest, dict[str, str]]:
    """Walk ``root`` without opening anything that is not a regular file inside it.

    Args:
        root: the folder (``data.root``).
        known_hashes: ``"device:inode:size:mtime_ns"`` -> SHA-256 from an earlier listing.

    Returns:
        The manifest, and the hashes of this listing's files (to pass next time).
    """
    root = Path(root)
    real_root = root.resolve()
    folders, files, links, refused, hashes = [], {}, {}, {}, {}
    pending = [Path(".")]
    while pending:
        folder = pending.pop()
        try:
            entries = sorted(os.scandir(root / folder), key=lambda entry: entry.name)
        except OSError as error:
            refused[folder.as_posix()] = f"cannot list: {error.strerror}"
            continue
        for entry in entries:
            relative = (folder / entry.name).as_posix()
            if entry.is_symlink():
                try:
                    target = Path(entry.path).resolve(strict=True)
                except (OSError, RuntimeError):
                    refused[relative] = "a symbolic link that loops or points nowhere"
                    continue
                if not target.is_relative_to(real_root):
                    refused[relative] = f"a symbolic link out of data.root (to {target})"
                    continue
                kind = target.stat().st_mode
                if not (stat.S_ISREG(kind) or stat.S_ISDIR(kind)):
                    refused[relative] = f"a symbolic link to {_kind(kind)} ({target})"
                    continue
                links[relative] = target.relative_to(real_root).as_posix()
                if stat.S_ISDIR(kind):
                    folders.append(relative)
                continue
            info = entry.stat(follow_symlinks=False)
            if stat.S_ISDIR(info.st_mode):
                folders.append(relative)
                pending.append(folder / entry.name)
            elif stat.S_ISREG(info.st_mode):
                key = f"{info.st_dev}:{info.st_ino}:{info.st_size}:{info.st_mtime_ns}"
                try:
                    hashes[key] = known_hashes.get(key) or file_sha256(Path(entry.path), follow_links=False)
                except OSError as error:
                    refused[relative] = f"cannot read: {error.strerror}"
                    continue
                files[relative] = {"size": info.st_size, "sha256": hashes[key]}
            else:
                refused[relative] = _kind(info.st_mode)
    for path, why in sorted(refused.items()):
        logger.warning("%s: refused, %s", root / path, why)
    return FolderManifest(sorted(folders), dict(sorted(files.items())), dict(sorted(links.items())), refused), hashes


def list_folder_cached(root: Path, hashes_path: Path) -> FolderManifest:
    """:func:`list_folder` with the hashes kept in ``hashes_path`` between runs (a JSON
    object of strings; anything else there is ignored and rebuilt)."""
    try:
        known = json.loads(Path(hashes_path).read_text())
    except (OSError, ValueError):
        known = {}
    if not isinstance(known, dict) or not all(isinstance(value, str) for value in known.values()):
        known = {}
    manifest, hashes = list_folder(root, known)
    write_json(hashes_path, hashes)
    return manifest


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device")):
        if test(mode):
            return f"{name}, not a file"
    return "not a regular file"


def file_sha256(path: Path, follow_links: bool = True) -> str:
    """The file's SHA-256 (hex), opened so that it cannot block on a FIFO or device, nor,
    with ``follow_links`` False, follow a link, even if the entry changed kind since it
    was listed.

    Raises:
        OSError: the file cannot be opened, or is not a regular file.
    """
    flags = os.O_RDONLY | os.O_NONBLOCK | (0 if follow_links else os.O_NOFOLLOW)
    descriptor = os.open(path, flags)
    with open(descriptor, "rb") as handle:
        if not stat.S_ISREG(os.fstat(descriptor).st_mode):
            raise OSError(0, "it stopped being a regular file while being listed")
        return hashlib.file_digest(handle, "sha256").hexdigest()
