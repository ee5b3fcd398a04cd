"""The folder source's listing: every regular file hashed once, nothing else ever opened."""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest
from conftest import returns_within

from nphm_core.sources import folder_manifest
from nphm_core.sources.folder_manifest import FolderManifest, list_folder, list_folder_cached


def _folder(root: Path) -> Path:
    for name in ("a/neutral", "a/smile", "b/neutral"):
        (root / name).mkdir(parents=True)
        (root / name / "scan.ply").write_bytes(name.encode())
    return root


def _listed_within(root: Path, seconds: float = 20.0) -> FolderManifest:
    """The listing, failing (not hanging) when it does not end in time."""
    return returns_within(seconds, lambda: list_folder(root, {})[0])


def test_files_and_folders_are_listed_with_their_hashes(tmp_path):
    manifest, hashes = list_folder(_folder(tmp_path / "scans"), {})
    assert manifest.folders == ["a", "a/neutral", "a/smile", "b", "b/neutral"]
    assert set(manifest.files) == {"a/neutral/scan.ply", "a/smile/scan.ply", "b/neutral/scan.ply"}
    assert manifest.files["a/smile/scan.ply"]["size"] == len(b"a/smile") and len(hashes) == 3
    assert manifest.refused == {} and FolderManifest.from_json(manifest.to_json()) == manifest


@pytest.mark.parametrize("changed", ["scan.ply", "textures/skin.png"])
def test_a_changed_file_under_a_scan_changes_that_scans_content_only(tmp_path, changed):
    root = _folder(tmp_path / "scans")
    path = root / "a/smile" / changed
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(b"one version")
    before = list_folder(root, {})[0]
    path.write_bytes(b"another version")
    after = list_folder(root, {})[0]
    assert after.content("a/smile") != before.content("a/smile")
    assert after.content("a/neutral") == before.content("a/neutral")


def test_a_texture_shared_in_the_subject_folder_is_part_of_each_of_its_scans(tmp_path):
    root = _folder(tmp_path / "scans")
    (root / "a/skin.png").write_bytes(b"one texture")
    before = list_folder(root, {})[0]
    (root / "a/skin.png").write_bytes(b"another texture")
    after = list_folder(root, {})[0]
    assert after.scan_content("a/smile") != before.scan_content("a/smile")
    assert after.scan_content("a/neutral") != before.scan_content("a/neutral")
    assert after.scan_content("b/neutral") == before.scan_content("b/neutral")


def test_links_to_folders_are_followed_for_subfolders_and_content(tmp_path):
    root = _folder(tmp_path / "scans")
    (root / "c").symlink_to(root / "a")
    (root / "a/frown").symlink_to(root / "a/smile")
    manifest = list_folder(root, {})[0]
    assert manifest.resolve("c/frown/scan.ply") == "a/smile/scan.ply"
    assert manifest.subfolders("c") == manifest.subfolders("a") == ["frown", "neutral", "smile"]
    assert manifest.content("c/frown") == manifest.content("a/smile") != manifest.content("a/neutral")
    (root / "a/up").symlink_to(root)  # a loop back up is hashed once, not forever
    assert list_folder(root, {})[0].content("a") != manifest.content("a")


def test_hashes_are_reused_while_a_file_is_unchanged(tmp_path, monkeypatch):
    root = _folder(tmp_path / "scans")
    cache = tmp_path / "runs/hashes.json"
    first = list_folder_cached(root, cache)
    read = []
    real = folder_manifest.file_sha256
    monkeypatch.setattr(folder_manifest, "file_sha256", lambda path, **options: read.append(path) or real(path, **options))
    (root / "b/neutral/scan.ply").write_bytes(b"replaced, longer than before")
    second = list_folder_cached(root, cache)
    assert [path.name for path in read] == ["scan.ply"] and read[0].parent.name == "neutral" and read[0].parent.parent.name == "b"
    assert second.files["a/smile/scan.ply"] == first.files["a/smile/scan.ply"]
    cache.write_text("[not an object of hashes]")
    assert list_folder_cached(root, cache) == second  # a broken cache is rebuilt, not trusted


@pytest.mark.skipif(not hasattr(os, "mkfifo") or not Path("/dev/zero").exists(), reason="needs POSIX FIFOs and /dev/zero")
def test_devices_fifos_and_links_that_leave_or_loop_are_refused_without_opening_them(tmp_path):
    root = _folder(tmp_path / "scans")
    outside = tmp_path / "elsewhere.ply"
    outside.write_bytes(b"not under the root")
    os.mkfifo(root / "a/neutral/scan.obj")
    (root / "a/smile/texture.png").symlink_to("/dev/zero")
    (root / "b/out.ply").symlink_to(outside)
    (root / "b/loop").symlink_to(root / "b/loop")
    (root / "b/same.ply").symlink_to(root / "a/smile/scan.ply")
    manifest = _listed_within(root)
    assert set(manifest.refused) == {"a/neutral/scan.obj", "a/smile/texture.png", "b/out.ply", "b/loop"}
    assert "FIFO" in manifest.refused["a/neutral/scan.obj"]
    assert "out of data.root (to /dev/zero)" in manifest.refused["a/smile/texture.png"]
    assert "out of data.root" in manifest.refused["b/out.ply"] and "loops" in manifest.refused["b/loop"]
    assert manifest.links == {"b/same.ply": "a/smile/scan.ply"}
    assert manifest.refused_in("a/neutral") == {"scan.obj": manifest.refused["a/neutral/scan.obj"]}
    assert set(manifest.files) == {"a/neutral/scan.ply", "a/smile/scan.ply", "b/neutral/scan.ply"}


def test_a_file_hash_follows_a_link_only_when_asked(tmp_path):
    target = tmp_path / "kit.npz"
    target.write_bytes(b"model")
    link = tmp_path / "link.npz"
    link.symlink_to(target)
    assert folder_manifest.file_sha256(link) == folder_manifest.file_sha256(target) == hashlib.sha256(b"model").hexdigest()
    with pytest.raises(OSError):
        folder_manifest.file_sha256(link, follow_links=False)
