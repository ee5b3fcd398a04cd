"""MediaPipe face mesh (468/478 points) -> iBUG-68, from the published correspondence.

Entries that name two MediaPipe points take their mean.
"""
from __future__ import annotations

import numpy as np

MEDIAPIPE_TO_IBUG68: tuple[tuple[int, ...], ...] = (
    # jaw contour 0-16
    (127,), (234,), (93,), (132, 58), (58, 172), (136,), (150,), (176,), (152,),
    (400,), (379,), (365,), (397, 288), (361,), (323,), (454,), (356,),
    # brows 17-26
    (70,), (63,), (105,), (66,), (107,), (336,), (296,), (334,), (293,), (300,),
    # nose 27-35
    (168,), (6,), (195,), (4, 5), (75,), (97,), (2,), (326,), (305,),
    # eyes 36-47
    (33,), (160,), (158,), (133,), (153,), (144,), (362,), (385,), (387,), (263,), (373,), (380,),
    # outer lips 48-59
    (61,), (40,), (37,), (0,), (267,), (270,), (291,), (321,), (405,), (17,), (181,), (91,),
    # inner lips 60-67
    (78,), (81,), (13,), (311,), (308,), (317,), (14,), (87,),
)


def _mapping_matrix() -> np.ndarray:
    matrix = np.zeros((68, 468))
    for ibug, sources in enumerate(MEDIAPIPE_TO_IBUG68):
        matrix[ibug, list(sources)] = 1.0 / len(sources)
    return matrix


def mediapipe_to_ibug68(points: np.ndarray) -> np.ndarray:
    """(68, D) iBUG-68 points from (468 or 478, D) MediaPipe face-mesh points."""
    return _mapping_matrix() @ points[:468]
