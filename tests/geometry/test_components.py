"""The subject's pieces of a scan are kept, the room's are not."""
from __future__ import annotations

import numpy as np
import trimesh

from nphm_core.geometry.components import piece_labels, subject_vertices


def _scene() -> tuple[np.ndarray, np.ndarray, list[int]]:
    """A head (radius 100), a loose ear beside it, a floor 1.3 m below, a ball 1.2 m away."""
    head = trimesh.creation.icosphere(subdivisions=3, radius=100.0)
    ear = trimesh.creation.box(extents=(10.0, 30.0, 20.0))
    ear.apply_translation([115.0, 0.0, 0.0])
    floor = trimesh.creation.box(extents=(2000.0, 2000.0, 1.0))
    floor.apply_translation([0.0, 0.0, -1300.0])
    ball = trimesh.creation.icosphere(subdivisions=2, radius=80.0)
    ball.apply_translation([1200.0, 0.0, 0.0])
    pieces = [head, ear, floor, ball]
    return (
        np.concatenate([p.vertices for p in pieces]),
        np.concatenate([p.faces + sum(len(q.vertices) for q in pieces[:i]) for i, p in enumerate(pieces)]),
        [len(p.vertices) for p in pieces],
    )


def test_pieces_are_the_connected_parts():
    vertices, faces, sizes = _scene()
    labels = piece_labels(len(vertices), faces)
    starts = np.cumsum([0, *sizes])
    assert len(np.unique(labels)) == 4
    for start, end in zip(starts[:-1], starts[1:]):
        assert len(np.unique(labels[start:end])) == 1


def test_the_head_and_what_touches_its_box_stay_the_room_goes():
    vertices, faces, sizes = _scene()
    kept = subject_vertices(vertices, faces)
    head, ear, floor, ball = np.split(kept, np.cumsum(sizes)[:-1])
    assert head.all() and ear.all() and not floor.any() and not ball.any()


def test_a_vertex_on_no_face_is_not_the_subjects():
    vertices, faces, _ = _scene()
    loose = np.concatenate([vertices, [[0.0, 0.0, 0.0]]])
    assert not subject_vertices(loose, faces)[-1]
