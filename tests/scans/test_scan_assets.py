"""A scan's named files (material library, texture image) are read only through
read_scan_asset: a FIFO, a device, a folder, a file outside the scans and an image too large
to decode are each refused in one line naming them, however the scan spells the name; what a
reader may open (an ordinary texture, a missing one) passes."""
from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np
import PIL.Image
import pytest
import trimesh
from conftest import returns_within

from nphm_core.pipeline.errors import ScanError
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.scans.scan_io import load_scan
from nphm_core.sources.acquire import FolderAcquisition, folder_scan_ids

needs_fifo = pytest.mark.skipif(not hasattr(os, "mkfifo") or not Path("/dev/zero").exists(), reason="needs POSIX FIFOs and /dev/zero")


def _textured_obj(folder: Path, library: str = "scan.mtl", image: str | None = "skin.png") -> Path:
    """A textured triangle pair as ``folder/scan.obj`` naming ``library``, which (when written
    here) names ``image``."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = [f"mtllib {library}", "usemtl skin", "v 0 0 0", "v 1 0 0", "v 0 1 0", "v 1 1 0"]
    lines += ["vt 0 0", "vt 1 0", "vt 0 1", "vt 1 1", "f 1/1 2/2 3/3", "f 2/2 4/4 3/3"]
    (folder / "scan.obj").write_text("\n".join(lines) + "\n")
    if library == "scan.mtl":
        (folder / "scan.mtl").write_text("newmtl skin\nKd 1 1 1\n" + (f"map_Kd {image}\n" if image else ""))
    return folder / "scan.obj"


def _png_header(path: Path, width: int, height: int) -> None:
    """A PNG whose header declares ``width`` x ``height`` pixels (no pixel data follows)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", b"") + chunk(b"IEND", b""))


def _loaded_within(scan: Path, root: Path, seconds: float = 20.0):
    """load_scan(scan, root), failing (not hanging) when it does not end in time; the
    ScanError it raises, if any, is returned."""
    return returns_within(seconds, lambda: load_scan(scan, asset_root=root), ScanError)


def test_an_ordinary_texture_and_a_missing_one_pass(tmp_path):
    scan = _textured_obj(tmp_path / "a" / "smile")
    PIL.Image.new("RGB", (8, 8), (200, 150, 120)).save(scan.parent / "skin.png")
    assert load_scan(scan, asset_root=tmp_path).texture is not None
    (scan.parent / "skin.png").unlink()
    assert load_scan(scan, asset_root=tmp_path).texture is None  # the reader warns
    (scan.parent / "scan.mtl").unlink()
    assert load_scan(scan, asset_root=tmp_path).texture is None


def test_a_texture_shared_by_a_subjects_scans_inside_the_root_passes(tmp_path):
    scan = _textured_obj(tmp_path / "a" / "smile", image="../skin.png")
    PIL.Image.new("RGB", (8, 8)).save(tmp_path / "a" / "skin.png")
    assert load_scan(scan, asset_root=tmp_path).texture is not None
    with pytest.raises(ScanError, match="which lies outside"):
        load_scan(scan)  # by default the files a scan names must lie in its own folder


@needs_fifo
@pytest.mark.parametrize(
    ("make", "image", "message"),
    [
        (lambda folder: os.mkfifo(folder / "skin.png"), "skin.png", "'skin.png', which is a FIFO, not a regular file"),
        (lambda folder: (folder / "skin.png").mkdir(), "skin.png", "'skin.png', which is a folder, not a regular file"),
        (lambda folder: None, "/dev/zero", "'/dev/zero', which lies outside"),
        (lambda folder: (folder / "skin.png").symlink_to("/dev/zero"), "skin.png", "'skin.png', which lies outside"),
        (lambda folder: None, "../../../elsewhere.png", "'../../../elsewhere.png', which lies outside"),
    ],
    ids=["fifo", "folder", "dev-zero", "link-to-dev-zero", "outside"],
)
def test_a_texture_a_reader_would_block_on_or_that_lies_outside_is_refused(tmp_path, make, image, message):
    root = tmp_path / "scans"
    scan = _textured_obj(root / "a" / "smile", image=image)
    (tmp_path / "elsewhere.png").write_bytes(b"not theirs")
    make(scan.parent)
    refused = _loaded_within(scan, root)
    assert isinstance(refused, ScanError) and str(refused).startswith(f"{scan}: names {message}"), refused
    assert "\n" not in str(refused)


@needs_fifo
@pytest.mark.parametrize(
    "spelling",
    ["# no mtllib {name}", "o head_mtllib {name}", "mtl\\\nlib {name}", "utf-16:mtllib {name}"],
    ids=["in-a-comment", "inside-a-word", "continued-line", "utf-16"],
)
def test_a_material_library_that_is_a_fifo_is_refused_however_the_obj_names_it(tmp_path, spelling):
    """trimesh finds ``mtllib`` anywhere in the decoded, joined text; the check sees what it
    asks for, so no spelling reaches the FIFO."""
    root = tmp_path / "scans"
    scan = _textured_obj(root / "a" / "smile")
    os.mkfifo(root / "pipe")
    line = spelling.removeprefix("utf-16:").format(name="../../pipe")
    text = line + "\n" + "\n".join(scan.read_text().splitlines()[1:]) + "\n"
    scan.write_bytes(text.encode("utf-16") if spelling.startswith("utf-16:") else text.encode())
    refused = _loaded_within(scan, root)
    assert isinstance(refused, ScanError) and "which is a FIFO, not a regular file" in str(refused), refused


def test_an_image_named_from_a_material_library_in_a_subfolder_is_held_to_the_root(tmp_path):
    """trimesh takes a library's image names relative to the scan's folder, not the library's."""
    root = tmp_path / "scans"
    scan = _textured_obj(root / "b" / "e", library="sub/m.mtl")
    (scan.parent / "sub").mkdir()
    (scan.parent / "sub" / "m.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd ../../../outside/red.png\n")
    (tmp_path / "outside").mkdir()
    PIL.Image.new("RGB", (4, 4), (255, 0, 0)).save(tmp_path / "outside" / "red.png")
    refused = _loaded_within(scan, root)
    assert isinstance(refused, ScanError) and "which lies outside" in str(refused), refused
    # in UTF-16, which trimesh decodes: refused, or at least never coloured from outside
    (scan.parent / "sub" / "m.mtl").write_bytes("newmtl skin\nKd 1 1 1\nmap_Kd ../../../outside/red.png\n".encode("utf-16"))
    loaded = _loaded_within(scan, root)
    if not isinstance(loaded, ScanError):
        assert loaded.texture is None or not (loaded.texture == (255, 0, 0)).all(axis=-1).any()


@needs_fifo
def test_a_material_library_that_is_a_fifo_or_outside_is_refused(tmp_path):
    root = tmp_path / "scans"
    scan = _textured_obj(root / "a" / "smile", library="fifo.mtl")
    os.mkfifo(scan.parent / "fifo.mtl")
    assert "'fifo.mtl', which is a FIFO, not a regular file" in str(_loaded_within(scan, root))
    (tmp_path / "theirs.mtl").write_text("newmtl skin\n")
    outside = _textured_obj(root / "b" / "smile", library="../../../theirs.mtl")
    assert "which lies outside" in str(_loaded_within(outside, root))


@needs_fifo
def test_a_ply_texture_file_that_is_a_fifo_is_refused(tmp_path):
    folder = tmp_path / "a" / "smile"
    folder.mkdir(parents=True)
    header = ["ply", "format ascii 1.0", "comment TextureFile skin.png", "element vertex 3", "property float x",
              "property float y", "property float z", "property float s", "property float t", "element face 1",
              "property list uchar int vertex_indices", "end_header"]  # fmt: skip
    rows = ["0 0 0 0 0", "1 0 0 1 0", "0 1 0 0 1", "3 0 1 2"]
    (folder / "scan.ply").write_text("\n".join(header + rows) + "\n")
    assert load_scan(folder / "scan.ply", asset_root=tmp_path).texture is None  # no such image: warned
    os.mkfifo(folder / "skin.png")
    refused = _loaded_within(folder / "scan.ply", tmp_path)
    assert isinstance(refused, ScanError) and "scan.ply: names 'skin.png', which is a FIFO" in str(refused), refused


def test_an_image_too_large_to_decode_is_refused_naming_it(tmp_path):
    scan = _textured_obj(tmp_path / "a" / "smile")
    _png_header(scan.parent / "skin.png", 20000, 20000)
    with pytest.raises(ScanError, match=r"texture image .*skin.png is too large to decode \(Image size \(400000000 pixels\)"):
        load_scan(scan, asset_root=tmp_path)


@needs_fifo
def test_acquire_fails_the_scan_whose_texture_is_a_fifo_alone_without_blocking(tmp_path):
    root = tmp_path / "scans"
    blocked = _textured_obj(root / "a" / "smile")
    os.mkfifo(blocked.parent / "skin.png")
    good = root / "a" / "neutral_open"
    good.mkdir(parents=True)
    trimesh.creation.icosphere(subdivisions=2, radius=100.0).export(good / "scan.ply")
    _, _, folders = folder_scan_ids(root)
    acquisition = FolderAcquisition(Layout(tmp_path / "project"), root, folders, "drop", "drop")
    with pytest.raises(ScanError, match="skin.png', which is a FIFO, not a regular file"):
        acquisition(ScanId("a", "smile"))
    assert acquisition(ScanId("a", "neutral_open"))["vertices"] == 162
    assert np.isfinite(load_scan(Layout(tmp_path / "project").scan_mesh(ScanId("a", "neutral_open"))).vertices).all()
