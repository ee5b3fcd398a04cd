"""Files other people send (a FLAME pickle, a landmark embedding, a training checkpoint, a
model folder) are read without running anything in them: a planted payload is refused in
one line, and the file it would have written never appears."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import scipy.sparse
import torch

from nphm_core.api import HeadModel
from nphm_core.api.head_model import FORMAT
from nphm_core.models.training import TrainingError, load_checkpoint
from nphm_core.pipeline.errors import ParamsError
from nphm_core.scans.flame_pickle import read_flame_pickle, read_landmark_embedding
from nphm_core.scans.morphable import load_model


class Payload:
    """Unpickled, it calls ``open(marker, "w")``: the file's existence shows that it ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _one_line(error: pytest.ExceptionInfo) -> str:
    text = str(error.value)
    assert "\n" not in text
    return text


EMBEDDING = {"full_lmk_faces_idx": np.arange(68)[None], "full_lmk_bary_coords": np.full((1, 68, 3), 1 / 3)}


def test_a_flame_pickle_with_a_payload_is_refused(tmp_path):
    marker, path = tmp_path / "ran", tmp_path / "generic_model.pkl"
    arrays = {"v_template": np.zeros((4, 3)), "f": np.array([[0, 1, 2]]), "J_regressor": scipy.sparse.csc_matrix(np.eye(2, 4))}
    with open(tmp_path / "plain.pkl", "wb") as handle:
        pickle.dump(arrays, handle, protocol=2)
    assert set(read_flame_pickle(tmp_path / "plain.pkl")) == set(arrays)  # arrays and sparse matrices read as before
    with open(path, "wb") as handle:
        pickle.dump({**arrays, "extra": Payload(marker)}, handle, protocol=2)
    with pytest.raises(ValueError) as error:
        read_flame_pickle(path)
    assert "refused to load io.open" in _one_line(error) and str(path) in _one_line(error)
    with pytest.raises(ValueError):
        load_model(path)
    assert not marker.exists()


def test_a_landmark_embedding_with_a_payload_is_refused(tmp_path):
    marker, path = tmp_path / "ran", tmp_path / "landmark_embedding.npy"
    np.save(tmp_path / "plain.npy", EMBEDDING, allow_pickle=True)
    faces, _ = read_landmark_embedding(tmp_path / "plain.npy")  # the kind of file FLAME ships reads as before
    np.testing.assert_array_equal(faces, np.arange(68))
    np.save(path, {**EMBEDDING, "extra": Payload(marker)}, allow_pickle=True)
    with pytest.raises(ValueError) as error:
        read_landmark_embedding(path)
    assert "refused to load io.open" in _one_line(error)
    assert not marker.exists()


def test_a_training_checkpoint_with_a_payload_is_refused(tmp_path):
    marker, path = tmp_path / "ran", tmp_path / "checkpoint.pt"
    torch.save({"step": 3, "network": {"w": torch.zeros(2)}, "extra": Payload(marker)}, path)
    with pytest.raises(TrainingError) as error:
        load_checkpoint(path)
    assert str(path) in _one_line(error) and "unreadable checkpoint" in _one_line(error)
    assert not marker.exists()


def test_a_model_folder_with_a_payload_is_refused(tmp_path):
    marker, folder = tmp_path / "ran", tmp_path / "model"
    folder.mkdir()
    (folder / "model.json").write_text(json.dumps({"format": FORMAT}))
    torch.save({"identity": {"w": torch.zeros(2)}, "extra": Payload(marker)}, folder / "weights.pt")
    with pytest.raises(ParamsError) as error:
        HeadModel.load(folder)
    assert "weights.pt: not a file of plain tensors; refused unread, nothing in it ran" in _one_line(error)
    assert not marker.exists()
