"""Shared fixtures: small meshes made here, the shared ICT data located without copying it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

PROJECT_ROOT = Path(__file__).resolve().parents[1]
ICT_DIR = PROJECT_ROOT.parent / "shared" / "data" / "ict-facekit"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def sphere() -> trimesh.Trimesh:
    """Unit icosphere, ~2.5k faces."""
    return trimesh.creation.icosphere(subdivisions=4, radius=1.0)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def requires_ict():
    return pytest.mark.skipif(
        not (ICT_DIR / "ict_facekit_light.npz").exists(),
        reason=f"ICT-FaceKit Light not found at {ICT_DIR} (shared data is not in this checkout)",
    )
