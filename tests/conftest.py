"""Shared fixtures: small meshes made here, the shared ICT data located without copying it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from nphm_core.sources.config import DataParams

PROJECT_ROOT = Path(__file__).resolve().parents[1]
ICT_NPZ = (PROJECT_ROOT / DataParams().ict_path).resolve()
"""The compact ICT-FaceKit file the pipeline reads by default (``data.ict_path``)."""
ICT_DIR = ICT_NPZ.parent


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Run the tests marked ``longest`` (end-to-end runs, minutes each) first, each beside
    one other test: under ``make test``'s ``-n 2 --maxschedchunk 1`` xdist hands every
    worker its first two tests in this order, so the longest start at once on different
    workers and the rest fill in around them, instead of one waiting for the other at the end."""
    slow = [item for item in items if item.get_closest_marker("longest")]
    quick = [item for item in items if not item.get_closest_marker("longest")]
    ordered = []
    for index, item in enumerate(slow):
        ordered += [item, *quick[index : index + 1]]
    items[:] = ordered + quick[len(slow) :]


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
        not ICT_NPZ.exists(),
        reason=f"ICT-FaceKit Light not found at {ICT_DIR} (shared data is not in this checkout)",
    )
