"""Reading a file someone else made: only a regular file, only up to a limit."""

from __future__ import annotations

import os

import pytest
from conftest import returns_within

from nphm_core.pipeline.untrusted_files import read_regular_file


def _read_within(path, limit):
    return returns_within(10, lambda: read_regular_file(path, limit), OSError, ValueError)


def test_a_regular_file_and_a_link_to_one_are_read(tmp_path):
    (tmp_path / "model.json").write_bytes(b"{}")
    (tmp_path / "link.json").symlink_to(tmp_path / "model.json")
    assert _read_within(tmp_path / "model.json", 10) == b"{}" == _read_within(tmp_path / "link.json", 10)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda path: os.mkfifo(path), "is a FIFO, not a regular file"),
        (lambda path: path.symlink_to("/dev/zero"), "is a character device, not a regular file"),
        (lambda path: path.mkdir(), "is a folder, not a regular file"),
        (lambda path: path.write_bytes(b"x" * 11), "is 11 bytes, more than the 10 allowed"),
    ],
    ids=["fifo", "dev-zero", "folder", "too-large"],
)
def test_anything_else_is_refused_without_blocking(tmp_path, make, message):
    path = tmp_path / "weights.pt"
    make(path)
    error = _read_within(path, 10)
    assert isinstance(error, ValueError) and str(error) == message


def test_a_missing_file_or_a_broken_link_is_not_found(tmp_path):
    (tmp_path / "broken").symlink_to(tmp_path / "gone")
    assert isinstance(_read_within(tmp_path / "missing", 10), FileNotFoundError)
    assert isinstance(_read_within(tmp_path / "broken", 10), FileNotFoundError)
