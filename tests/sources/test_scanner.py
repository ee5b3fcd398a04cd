"""The simulated scanner: its truth is consistent with its scan."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import ICT_NPZ, requires_ict
from scipy.spatial import cKDTree

from nphm_core.geometry.units import NPHM_UNITS_PER_METRE
from nphm_core.scans.morphable import Region
from nphm_core.sources.albedo import paint_albedo
from nphm_core.sources.config import ScannerParams
from nphm_core.sources.expressions import EXPRESSIONS, expression_parameters
from nphm_core.sources.scanner import SubjectStyle, simulate_scan

pytestmark = requires_ict()


@pytest.fixture(scope="module")
def model():
    from nphm_core.sources.ict import load_ict_model

    return load_ict_model(ICT_NPZ)


@pytest.fixture(scope="module")
def scanned(model):
    rng = np.random.default_rng(11)
    albedo = paint_albedo(model.v_template, model.landmarks(model.v_template), model.vertex_regions)
    shape = rng.normal(size=model.num_shape)
    expression, pose = expression_parameters(model, "smile")
    params = ScannerParams(vertices=40000)
    scan, truth = simulate_scan(model, albedo, shape, expression, pose, SubjectStyle.random(rng), params, rng)
    return scan, truth, shape, expression, pose, params


def test_true_transform_maps_scan_truth_to_the_canonical_model(model, scanned):
    scan, truth, shape, expression, pose, _ = scanned
    canonical = truth.scale * truth.landmarks @ truth.rotation.T + truth.translation
    expected = NPHM_UNITS_PER_METRE * model.landmarks(model.vertices(shape, expression, pose))
    np.testing.assert_allclose(canonical, expected, atol=1e-9)
    assert truth.scale == pytest.approx(0.004)
    np.testing.assert_allclose(truth.rotation @ truth.rotation.T, np.eye(3), atol=1e-12)


def test_pose_is_within_the_configured_range(scanned):
    _, truth, *_ , params = scanned
    yaw = np.degrees(np.arctan2(truth.rotation[0, 2], truth.rotation[2, 2]))
    assert abs(yaw) <= params.yaw_deg + params.roll_deg + 1.0


def test_true_vertex_positions_lie_on_the_scan(model, scanned):
    scan, truth, *_ = scanned
    face = (model.vertex_regions == Region.FACE) & ~truth.hair_mask
    distance, _ = cKDTree(scan.vertices).query(truth.vertex_positions[face])
    seen = distance < 5.0  # the rest fell into holes or unseen parts
    assert seen.mean() > 0.8
    # Decimation, detail and sensor noise keep the surface within about a millimetre.
    assert np.median(distance[seen]) < 1.0


def test_scan_is_remeshed_coloured_and_has_holes(model, scanned):
    scan, *_ , params = scanned
    assert len(scan.vertices) != model.num_vertices
    assert 0.7 * params.vertices < len(scan.vertices) < 1.3 * params.vertices
    assert scan.vertex_colors is not None and scan.vertex_colors.std() > 10
    edges = np.sort(scan.faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 1).sum() > 100  # open boundaries: unseen regions and dropouts


def test_every_named_expression_applies(model):
    for name in EXPRESSIONS:
        expression, pose = expression_parameters(model, name)
        assert expression.shape == (model.num_expression,) and pose.shape == (15,)
    assert expression_parameters(model, "mouth_open")[0][model.expression_index("jawOpen")] == 1.0
    with pytest.raises(ValueError, match="unknown expression"):
        expression_parameters(model, "grimace")
