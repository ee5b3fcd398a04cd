"""Anchor choice: symmetric pairs, axis anchors, weight sharing, the NPM configuration."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from nphm_core.models.anchors import AnchorLayout, choose_anchors, split_anchor_count


def symmetric_template() -> np.ndarray:
    """An ellipsoid head whose vertices are exactly mirror-symmetric across x = 0."""
    vertices = np.asarray(trimesh.creation.icosphere(subdivisions=4).vertices) * [0.3, 0.45, 0.35]
    right = vertices[vertices[:, 0] > 1e-9]
    axis = vertices[np.abs(vertices[:, 0]) <= 1e-9]
    return np.concatenate([right, right * [-1, 1, 1], axis])


@pytest.mark.parametrize("count, pairs, axis", [(39, 16, 7), (26, 10, 6), (12, 5, 2), (1, 0, 0)])
def test_anchor_counts_split_like_the_reference(count, pairs, axis):
    assert split_anchor_count(count) == (pairs, axis)
    assert 2 * pairs + axis == (count if count > 1 else 0)


@pytest.mark.parametrize("count", [12, 26, 39])
def test_pairs_are_mirror_images_and_axis_anchors_sit_on_the_axis(count):
    vertices = symmetric_template()
    layout = choose_anchors(vertices, np.ones(len(vertices), bool), count, symmetric=True, face=vertices[:, 2] > 0.1)
    assert layout.count == count and len(np.unique(layout.vertex_ids)) == count
    positions = vertices[layout.vertex_ids]
    paired = layout.partner >= 0
    np.testing.assert_allclose(positions[layout.partner[paired]], positions[paired] * [-1, 1, 1], atol=1e-9)
    assert np.all(np.abs(positions[~paired, 0]) < 0.01)
    pairs, axis = split_anchor_count(count)
    assert (~paired).sum() == axis and layout.members == pairs + axis
    # The two anchors of a pair share a member; exactly one of them is mirrored.
    for first in np.flatnonzero(paired):
        second = layout.partner[first]
        assert layout.member[first] == layout.member[second]
        assert layout.mirrored[first] != layout.mirrored[second]


def test_face_density_puts_more_anchors_on_the_face():
    vertices = symmetric_template()
    face = vertices[:, 2] > 0.15
    plain = choose_anchors(vertices, np.ones(len(vertices), bool), 39, True, face=face, face_density=1.0)
    dense = choose_anchors(vertices, np.ones(len(vertices), bool), 39, True, face=face, face_density=2.0)
    assert face[dense.vertex_ids].sum() > face[plain.vertex_ids].sum()


def test_without_symmetry_every_anchor_has_its_own_member():
    vertices = symmetric_template()
    symmetric = choose_anchors(vertices, np.ones(len(vertices), bool), 39, True)
    free = choose_anchors(vertices, np.ones(len(vertices), bool), 39, False)
    np.testing.assert_array_equal(symmetric.vertex_ids, free.vertex_ids)
    assert free.members == 39 and not free.mirrored.any() and not free.symmetric


def test_npm_has_no_local_anchors_and_bad_counts_are_refused():
    vertices = symmetric_template()
    assert choose_anchors(vertices, np.ones(len(vertices), bool), 1, True).count == 0
    with pytest.raises(ValueError, match="anchor count 2"):
        choose_anchors(vertices, np.ones(len(vertices), bool), 2, True)


def test_layout_round_trips_and_a_bad_file_is_named(tmp_path):
    vertices = symmetric_template()
    layout = choose_anchors(vertices, np.ones(len(vertices), bool), 12, True)
    layout.save(tmp_path / "anchors.npz")
    loaded = AnchorLayout.load(tmp_path / "anchors.npz")
    np.testing.assert_array_equal(loaded.member, layout.member)
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(ValueError, match="bad.npz: not a readable anchor layout"):
        AnchorLayout.load(tmp_path / "bad.npz")
