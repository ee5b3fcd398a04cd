import numpy as np
from scipy.spatial.transform import Rotation

from nphm_core.geometry.angles import angle_between_deg, rotation_angle_deg


def test_rotation_angles_match_scipy_and_never_leave_the_domain():
    rng = np.random.default_rng(0)
    rotations = Rotation.random(200, random_state=rng)
    expected = np.degrees(rotations.magnitude())
    found = [rotation_angle_deg(matrix) for matrix in rotations.as_matrix()]
    np.testing.assert_allclose(found, expected, atol=1e-9)
    # A trace a bit above 3 (an exact rotation after float products) is 0, not NaN.
    nudged = np.eye(3) * (1.0 + 4e-16)
    assert (np.trace(nudged) - 1) / 2 > 1.0 and rotation_angle_deg(nudged) == 0.0
    small = Rotation.from_rotvec([1e-9, 0.0, 0.0]).as_matrix()
    assert abs(rotation_angle_deg(small) - np.degrees(1e-9)) < 1e-15
    assert abs(rotation_angle_deg(np.diag([1.0, -1.0, -1.0])) - 180.0) < 1e-12


def test_angles_between_vectors_against_arccos_of_unit_vectors():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(100, 3)), rng.normal(size=(100, 3)) * 5.0
    cosines = np.sum(a * b, axis=1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    np.testing.assert_allclose(angle_between_deg(a, b), np.degrees(np.arccos(cosines)), atol=1e-7)
    assert angle_between_deg([1.0, 0.0, 0.0], [1.0, 1e-12, 0.0]) > 0.0
    assert angle_between_deg([0.0, 0.0, 2.0], [0.0, 0.0, -1.0]) == 180.0
