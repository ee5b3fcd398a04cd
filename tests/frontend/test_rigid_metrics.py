"""The truth-based split of a rigid rotation error (frontend.metrics.pose_rotations)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nphm_core.frontend.config import RigidAlignParams
from nphm_core.frontend.metrics import pose_rotations
from nphm_core.geometry.angles import rotation_angle_deg
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT, NPHM_UNITS_PER_METRE


@pytest.fixture(scope="module")
def model(synthetic_head):
    return synthetic_head


def _truth(model, turn_deg: float, pose: Rotation) -> dict:
    """A scan's truth: the mean head, turned by ``turn_deg`` about the ear-to-ear axis
    through its centroid (as an identity draw can turn it), placed in a scanner frame (mm)
    by the inverse of ``pose``; ``rotation`` is the scanner pose only."""
    canonical = NPHM_UNITS_PER_METRE * model.v_template
    centre = canonical.mean(axis=0)
    turned = (canonical - centre) @ Rotation.from_euler("x", turn_deg, degrees=True).as_matrix().T + centre
    rotation, scale, translation = pose.as_matrix(), 1.0 / MM_PER_CANONICAL_UNIT, np.array([0.1, -0.2, 0.05])
    raw = (turned - translation) @ rotation / scale
    return {
        "rotation": rotation, "scale": np.float64(scale), "translation": translation,
        "vertex_positions": raw, "landmarks": model.landmarks(raw),
    }  # fmt: skip


def test_the_split_recovers_a_known_turn_of_the_head_and_of_the_estimate(model):
    pose = Rotation.from_euler("xyz", [12.0, -25.0, 4.0], degrees=True)
    params = RigidAlignParams()
    target = NPHM_UNITS_PER_METRE * model.landmarks(model.v_template)
    mean_head = NPHM_UNITS_PER_METRE * model.v_template

    exact = _truth(model, 0.0, pose)
    vs_ideal, ideal, drawn = pose_rotations(exact, pose.as_matrix(), target, mean_head, params)
    assert max(vs_ideal, ideal, drawn) < 1e-3

    off = Rotation.from_euler("y", 3.0, degrees=True) * pose
    vs_ideal, ideal, drawn = pose_rotations(exact, off.as_matrix(), target, mean_head, params)
    assert vs_ideal == pytest.approx(3.0, abs=1e-3) and max(ideal, drawn) < 1e-3

    turned = _truth(model, 5.0, pose)
    vs_ideal, ideal, drawn = pose_rotations(turned, pose.as_matrix(), target, mean_head, params)
    assert drawn == pytest.approx(5.0, abs=1e-3), "the drawn head's own turn"
    assert ideal == pytest.approx(5.0, abs=1e-3), "the landmarks turn with it"
    assert vs_ideal == pytest.approx(5.0, abs=1e-3)
    assert rotation_angle_deg(np.eye(3)) == 0.0
