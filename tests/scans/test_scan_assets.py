"""A scan's named files (material library, texture image) are checked before any reader opens
them: a FIFO, a device, a file outside the scans and an image too large to decode are each
refused in one line naming them; what a reader may open (an ordinary texture, a missing one)
passes."""
from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np
import PIL.Image
import pytest
import trimesh

from nphm_core.pipeline.errors import ScanError
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.scans.scan_assets import check_scan_assets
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


def test_an_ordinary_texture_and_a_missing_one_pass(tmp_path):
    scan = _textured_obj(tmp_path / "a" / "smile")
    PIL.Image.new("RGB", (8, 8), (200, 150, 120)).save(scan.parent / "skin.png")
    check_scan_assets(scan, tmp_path)
    assert load_scan(scan).texture is not None
    (scan.parent / "skin.png").unlink()
    check_scan_assets(scan, tmp_path)  # the reader warns and reads the scan without colour
    (scan.parent / "scan.mtl").unlink()
    check_scan_assets(scan, tmp_path)


def test_a_texture_shared_by_a_subjects_scans_inside_the_root_passes(tmp_path):
    scan = _textured_obj(tmp_path / "a" / "smile", image="../skin.png")
    PIL.Image.new("RGB", (8, 8)).save(tmp_path / "a" / "skin.png")
    check_scan_assets(scan, tmp_path)


@needs_fifo
@pytest.mark.parametrize(
    ("make", "image", "message"),
    [
        (lambda folder: os.mkfifo(folder / "skin.png"), "skin.png", "'skin.png', which is not a regular file"),
        (lambda folder: None, "/dev/zero", "'/dev/zero', which lies outside"),
        (lambda folder: (folder / "skin.png").symlink_to("/dev/zero"), "skin.png", "'skin.png', which lies outside"),
        (lambda folder: None, "../../../elsewhere.png", "'../../../elsewhere.png', which lies outside"),
    ],
    ids=["fifo", "dev-zero", "link-to-dev-zero", "outside"],
)
def test_a_texture_a_reader_would_block_on_or_that_lies_outside_is_refused(tmp_path, make, image, message):
    root = tmp_path / "scans"
    scan = _textured_obj(root / "a" / "smile", image=image)
    (tmp_path / "elsewhere.png").write_bytes(b"not theirs")
    make(scan.parent)
    with pytest.raises(ScanError, match=rf"^{scan}: names {message}") as refused:
        check_scan_assets(scan, root)
    assert "\n" not in str(refused.value)


@needs_fifo
def test_a_material_library_that_is_a_fifo_or_outside_is_refused(tmp_path):
    root = tmp_path / "scans"
    scan = _textured_obj(root / "a" / "smile", library="fifo.mtl")
    os.mkfifo(scan.parent / "fifo.mtl")
    with pytest.raises(ScanError, match="'fifo.mtl', which is not a regular file"):
        check_scan_assets(scan, root)
    (tmp_path / "theirs.mtl").write_text("newmtl skin\n")
    outside = _textured_obj(root / "b" / "smile", library="../../../theirs.mtl")
    with pytest.raises(ScanError, match="which lies outside"):
        check_scan_assets(outside, root)


@needs_fifo
def test_a_ply_texture_file_that_is_a_fifo_is_refused(tmp_path):
    mesh = trimesh.creation.box()
    folder = tmp_path / "a" / "smile"
    folder.mkdir(parents=True)
    ply = trimesh.exchange.ply.export_ply(mesh, encoding="ascii").replace(b"ply\nformat ascii 1.0\n", b"ply\nformat ascii 1.0\ncomment TextureFile skin.png\n")
    (folder / "scan.ply").write_bytes(ply)
    check_scan_assets(folder / "scan.ply", tmp_path)  # no such image yet: left to the reader
    os.mkfifo(folder / "skin.png")
    with pytest.raises(ScanError, match=r"scan.ply: names 'skin.png', which is not a regular file"):
        check_scan_assets(folder / "scan.ply", tmp_path)


def test_an_image_too_large_to_decode_is_refused_naming_it(tmp_path):
    scan = _textured_obj(tmp_path / "a" / "smile")
    _png_header(scan.parent / "skin.png", 20000, 20000)
    with pytest.raises(ScanError, match=r"texture image .*skin.png is too large to decode \(Image size \(400000000 pixels\)"):
        check_scan_assets(scan, tmp_path)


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
    with pytest.raises(ScanError, match="skin.png', which is not a regular file"):
        acquisition(ScanId("a", "smile"))
    assert acquisition(ScanId("a", "neutral_open"))["vertices"] == 162
    assert np.isfinite(load_scan(Layout(tmp_path / "project").scan_mesh(ScanId("a", "neutral_open"))).vertices).all()
