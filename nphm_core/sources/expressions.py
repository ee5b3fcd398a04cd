"""Named expressions (a FaceWarehouse-style list) as ARKit-style blendshape recipes.

A recipe gives blendshape weights by ARKit name plus a jaw opening and a lateral jaw shift
in [-1, 1]. :func:`expression_parameters` turns it into one model's coefficients: models
with ``jawOpen``/``jawLeft``/``jawRight`` blendshapes (ICT) take the jaw as blendshape
weights, the others (the synthetic head) as a rotation of FLAME's jaw joint.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from nphm_core.scans.morphable import JOINT_NAMES, MorphableModel

JAW_OPEN_RADIANS = 0.32
"""Jaw joint rotation (about +x, FLAME's opening direction) of a fully open mouth."""

JAW_LATERAL_RADIANS = 0.08


@dataclasses.dataclass(frozen=True)
class ExpressionRecipe:
    weights: dict[str, float]
    jaw_open: float = 0.0
    jaw_lateral: float = 0.0


def _sym(name: str, weight: float) -> dict[str, float]:
    return {f"{name}_L": weight, f"{name}_R": weight}


EXPRESSIONS: dict[str, ExpressionRecipe] = {
    "neutral_open": ExpressionRecipe({}, jaw_open=0.35),
    "neutral": ExpressionRecipe({}),
    "mouth_open": ExpressionRecipe({}, jaw_open=1.0),
    "smile": ExpressionRecipe(_sym("mouthSmile", 0.9) | _sym("cheekSquint", 0.3)),
    "smile_open": ExpressionRecipe(_sym("mouthSmile", 0.8), jaw_open=0.5),
    "brow_raise": ExpressionRecipe({"browInnerUp": 0.9, "browInnerUp_L": 0.9, "browInnerUp_R": 0.9} | _sym("browOuterUp", 0.9)),
    "brow_lower": ExpressionRecipe(_sym("browDown", 0.9)),
    "kiss": ExpressionRecipe({"mouthPucker": 1.0}),
    "lip_funnel": ExpressionRecipe({"mouthFunnel": 0.9}, jaw_open=0.2),
    "jaw_left": ExpressionRecipe({"jawLeft": 0.8}, jaw_open=0.2, jaw_lateral=0.8),
    "jaw_right": ExpressionRecipe({"jawRight": 0.8}, jaw_open=0.2, jaw_lateral=-0.8),
    "jaw_forward": ExpressionRecipe({"jawForward": 0.8}, jaw_open=0.15),
    "mouth_left": ExpressionRecipe({"mouthLeft": 0.9}),
    "mouth_right": ExpressionRecipe({"mouthRight": 0.9}),
    "dimpler": ExpressionRecipe(_sym("mouthDimple", 0.9)),
    "chin_raise": ExpressionRecipe({"mouthShrugLower": 0.9}),
    "lip_roll": ExpressionRecipe({"mouthRollLower": 0.8, "mouthRollUpper": 0.8}),
    "cheek_puff": ExpressionRecipe({"cheekPuff": 0.9, "cheekPuff_L": 0.9, "cheekPuff_R": 0.9}),
    "sneer": ExpressionRecipe(_sym("noseSneer", 0.9)),
    "lip_press": ExpressionRecipe(_sym("mouthPress", 0.9)),
    "mouth_stretch": ExpressionRecipe(_sym("mouthStretch", 0.9), jaw_open=0.3),
    "eyes_closed": ExpressionRecipe(_sym("eyeBlink", 1.0)),
    "sad": ExpressionRecipe(_sym("mouthFrown", 0.9) | {"browInnerUp": 0.5, "browInnerUp_L": 0.5, "browInnerUp_R": 0.5}),
}
"""23 expressions; ``neutral_open`` (the canonical expression) first."""


def expression_parameters(
    model: MorphableModel, name: str, intensity: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients of expression ``name`` for ``model``.

    Args:
        model: the morphable model (its ``expression_names`` select what applies).
        name: a key of :data:`EXPRESSIONS`.
        intensity: scales every weight (a subject's own strength of the expression).

    Returns:
        expression: (E,) float64 blendshape weights (names the model lacks are ignored).
        pose: (15,) float64 FLAME pose, axis-angle per joint (only the jaw is non-zero).
    """
    if name not in EXPRESSIONS:
        raise ValueError(f"unknown expression {name!r}; known: {', '.join(EXPRESSIONS)}")
    recipe = EXPRESSIONS[name]
    expression = np.zeros(model.num_expression)
    for blendshape, weight in recipe.weights.items():
        if blendshape in model.expression_names:
            expression[model.expression_index(blendshape)] = weight * intensity
    pose = np.zeros((len(JOINT_NAMES), 3))
    jaw = JOINT_NAMES.index("jaw")
    if "jawOpen" in model.expression_names:
        expression[model.expression_index("jawOpen")] = recipe.jaw_open * intensity
    else:
        pose[jaw, 0] = recipe.jaw_open * intensity * JAW_OPEN_RADIANS
        pose[jaw, 1] = recipe.jaw_lateral * intensity * JAW_LATERAL_RADIANS
    return np.clip(expression, 0.0, 1.0), pose.reshape(-1)
