"""Supervision sampling: expression pairs follow the registrations; identity samples lie
on the scan with its normals; the split of subjects."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from toy_training import EXPRESSIONS, FACE_SHIFT, sphere_project

from nphm_core.models.sample_sdf import SubjectSamples, canonical_expressions, expression_pairs
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.layout import Layout, SubjectId
from nphm_core.pipeline.runner import FAILED, OK
from nphm_core.scans.split import split_subjects


def test_pairs_carry_points_by_barycentrics_and_offset_along_normals():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    neutral = np.asarray(sphere.vertices) * 0.3
    faces = np.asarray(sphere.faces)
    # A similarity moves the posed registration: a pair's posed point is the same map of
    # its neutral point when the offsets along the normal are scaled along with it.
    rotation = trimesh.transformations.rotation_matrix(0.3, [0, 1, 0])[:3, :3]
    posed = 1.2 * neutral @ rotation.T + [0.05, 0, 0]
    pairs = expression_pairs(neutral, posed, faces, 4000, [0.0], np.random.default_rng(0))
    np.testing.assert_allclose(pairs[:, 3:], 1.2 * pairs[:, :3] @ rotation.T + [0.05, 0, 0], atol=1e-5)
    # Offsets along the normal of a sphere change the radius by N(0, sigma) per share.
    offsets = expression_pairs(neutral, neutral, faces, 20000, [0.01, 0.002], np.random.default_rng(1))
    radius_change = np.linalg.norm(offsets[:, :3], axis=1) - 0.3
    np.testing.assert_allclose(offsets[:, :3], offsets[:, 3:], atol=1e-6)
    assert 0.004 < radius_change.std() < 0.009  # a mix of 0.01 and 0.002 (flat facets shift it slightly)


def test_identity_samples_lie_on_the_scan_and_split_into_face_and_rest(tmp_path):
    layout, subjects = sphere_project(tmp_path, radii=(0.3,))
    samples = SubjectSamples(layout, subjects[0])
    rng = np.random.default_rng(0)
    face = samples.surface_points("face", 500, rng)
    rest = samples.surface_points("non_face", 500, rng)
    for part in (face, rest):
        assert np.abs(np.linalg.norm(part[:, :3], axis=1) - 0.3).max() < 0.01  # icosphere facets
        assert np.all(np.einsum("ij,ij->i", part[:, :3], part[:, 3:]) > 0)  # outward normals
    # The face region is z > 0.3 of the unit sphere plus face_distance_mm (20 mm = 0.08 units).
    assert face[:, 2].min() > 0.3 * 0.3 - 0.08 and rest[:, 2].max() < 0.3 * 0.3 + 0.01
    manifest = json.loads(layout.sample_manifest(subjects[0]).read_text())
    assert manifest["training_pairs"] + manifest["held_back_pairs"] == manifest["pairs_per_scan"]
    held = samples.held_back_pairs(1)
    moved = held[:, 3:] - held[:, :3]
    np.testing.assert_allclose(
        moved, np.broadcast_to([0.0, -0.02, 0.01], moved.shape), atol=1e-5
    )  # face region moved rigidly


def test_posed_samples_lie_on_each_expressions_scan(tmp_path):
    """One block per expression in the manifest's order; the smile block on the moved face cap."""
    layout, subjects = sphere_project(tmp_path, radii=(0.3,))
    samples = SubjectSamples(layout, subjects[0])
    manifest = json.loads(layout.sample_manifest(subjects[0]).read_text())
    assert samples.posed.shape == (2, 3000, 6) and manifest["posed_surface_points"] == {"face": 2000, "non_face": 1000}
    neutral, smile = (samples.posed_surface_points(manifest["expressions"].index(name), 3000, np.random.default_rng(0)) for name in EXPRESSIONS)
    assert np.abs(np.linalg.norm(neutral[:, :3], axis=1) - 0.3).max() < 0.01
    cap = smile[:, 2] > 0.3 * 0.3 + 0.03  # well inside the moved face region
    assert cap.sum() > 1000
    assert np.abs(np.linalg.norm(smile[cap, :3] - FACE_SHIFT, axis=1) - 0.3).max() < 0.01
    assert np.abs(np.linalg.norm(smile[cap, :3], axis=1) - 0.3).mean() > 0.005  # not the neutral sphere


def test_split_holds_out_the_last_subjects_in_sorted_order():
    subjects = [SubjectId(s) for s in ("b", "a", "d", "c")]
    train, held = split_subjects(subjects, 1)
    assert [s.subject for s in train] == ["a", "b", "c"] and [s.subject for s in held] == ["d"]
    with pytest.raises(ValueError, match="split.held_out: 4 held out, but there are only 4 subjects"):
        split_subjects(subjects, 4)


def test_the_canonical_expression_is_found_by_name_or_by_position(tmp_path):
    """NPHM-release subjects number their expressions: position 0 is folder 000, even when
    that scan failed; a subject without it is skipped with its name and the name sought."""
    layout = Layout(tmp_path)
    acquired = [("p1/000", OK), ("p1/001", OK), ("p2/000", FAILED), ("p2/001", OK), ("p3/-", FAILED)]
    write_json(layout.report("acquire"), {"items": [{"item": item, "status": status} for item, status in acquired]})
    registered = {"p1": ["000", "001"], "p2": ["001"]}
    items = {SubjectId("p1"): "f1", SubjectId("p2"): "f2"}
    names, skipped = canonical_expressions(layout, 0, items, registered)
    assert names == {"p1": "000"}
    assert [r.item for r in skipped] == ["p2"] and "p2/000 was not registered" in skipped[0].reason
    names, skipped = canonical_expressions(layout, "001", items, registered)
    assert names == {"p1": "001", "p2": "001"} and skipped == []
    names, skipped = canonical_expressions(layout, "neutral_open", items, registered)
    assert names == {} and "subject p1: no canonical expression 'neutral_open' (its expressions: 000, 001)" in skipped[0].reason
    _, skipped = canonical_expressions(layout, 5, items, registered)
    assert "no canonical expression position 5" in skipped[0].reason
