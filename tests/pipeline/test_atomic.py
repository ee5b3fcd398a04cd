import errno
import json
import os

import numpy as np
import pytest

from nphm_core.pipeline import atomic
from nphm_core.pipeline.atomic import atomic_path, write_json, write_npz, write_torch
from nphm_core.pipeline.errors import WriteError


def test_write_json_and_npz_round_trip(tmp_path):
    write_json(tmp_path / "a/b.json", {"x": np.float32(1.5), "y": np.arange(3)})
    assert json.loads((tmp_path / "a/b.json").read_text()) == {"x": 1.5, "y": [0, 1, 2]}
    write_npz(tmp_path / "c.npz", v=np.eye(3))
    np.testing.assert_array_equal(np.load(tmp_path / "c.npz")["v"], np.eye(3))


def test_failed_write_leaves_previous_file_and_no_temporaries(tmp_path):
    target = tmp_path / "out.json"
    write_json(target, {"version": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text('{"version": 2, "trunc')
            raise RuntimeError("killed mid-write")
    assert json.loads(target.read_text()) == {"version": 1}
    assert os.listdir(tmp_path) == ["out.json"]


def test_artifacts_get_the_mode_a_plain_open_gives(tmp_path):
    """Readable by the other users of a shared file system (0666 less the umask), not
    the temporary-file helper's 0600."""
    previous = os.umask(0o022)
    try:
        write_json(tmp_path / "shared.json", {"a": 1})
    finally:
        os.umask(previous)
    assert (tmp_path / "shared.json").stat().st_mode & 0o777 == 0o644


def test_a_full_disk_is_one_line_naming_the_file(tmp_path, monkeypatch):
    target = tmp_path / "render" / "depth.npy"

    def no_space(*_):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", no_space)
    with pytest.raises(WriteError, match=rf"^{target}: cannot write \(disk full\)$"):
        write_npz(target, v=np.zeros(3))
    assert not [p for p in target.parent.iterdir()]  # no temporary left behind


def test_a_writer_failing_on_a_full_disk_is_named_too(tmp_path, monkeypatch):
    """torch reports a full disk as a RuntimeError: it becomes the same one line; other
    RuntimeErrors pass through."""
    target = tmp_path / "checkpoint.pt"
    monkeypatch.setattr(atomic, "_disk_full", lambda folder: True)
    with pytest.raises(WriteError, match=rf"^{target}: cannot write \(disk full\)$"):
        with atomic_path(target):
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 409600")
    monkeypatch.setattr(atomic, "_disk_full", lambda folder: False)
    with pytest.raises(RuntimeError, match="a bug"):
        with atomic_path(target):
            raise RuntimeError("a bug")


def test_an_unwritable_folder_is_one_line_naming_the_file(tmp_path, monkeypatch):
    target = tmp_path / "metrics" / "render.json"

    def denied(*_, **__):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(atomic.tempfile, "mkstemp", denied)
    with pytest.raises(WriteError, match=rf"^{target}: cannot write \(permission denied\)$"):
        write_json(target, {})



def test_equal_arrays_and_tensors_give_equal_bytes(tmp_path, monkeypatch):
    """An archive written later, under another temporary name, has the same bytes (np.savez
    would date its members; torch.save would name its folder after the temporary file)."""
    import time

    import torch

    arrays = {"points": np.arange(12, dtype=np.float32).reshape(4, 3), "ids": np.array([3, 1, 2])}
    write_npz(tmp_path / "a.npz", **arrays)
    write_torch(tmp_path / "a.pt", {"weight": torch.arange(6.0), "step": 3})
    clock = time.time()
    monkeypatch.setattr(time, "time", lambda: clock + 86400.0)
    write_npz(tmp_path / "b.npz", **arrays)
    write_torch(tmp_path / "b.pt", {"weight": torch.arange(6.0), "step": 3})
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    assert (tmp_path / "a.pt").read_bytes() == (tmp_path / "b.pt").read_bytes()
    with np.load(tmp_path / "b.npz") as loaded:
        assert sorted(loaded.files) == ["ids", "points"]
        np.testing.assert_array_equal(loaded["points"], arrays["points"])
    assert torch.load(tmp_path / "b.pt", weights_only=True)["step"] == 3
