import json
import os

import numpy as np
import pytest

from nphm_core.core.atomic import atomic_path, write_json, write_npz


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
