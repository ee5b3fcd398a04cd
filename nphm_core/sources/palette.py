"""The one albedo palette of the simulated sources: RGB, 0-255, float64 (3,) each.

Both painters draw from it: the procedural head's (``synthetic_head.albedo``) and the one
for models that come without colour (``sources.albedo``, ICT-FaceKit).
"""
from __future__ import annotations

import numpy as np

SKIN = np.array([222.0, 174.0, 146.0])
BROW = np.array([62.0, 46.0, 38.0])
LIP = np.array([184.0, 88.0, 90.0])
LASH = np.array([35.0, 26.0, 24.0])
NOSTRIL = np.array([105.0, 62.0, 56.0])
LID_GAP = np.array([130.0, 72.0, 72.0])
"""The moist skin in the gap between lids and eyeball."""
MOUTH = np.array([48.0, 20.0, 24.0])
"""The mouth interior."""
SCLERA = np.array([236.0, 232.0, 224.0])
PUPIL = np.array([14.0, 12.0, 12.0])
EYE_SHADOW = np.array([38.0, 30.0, 30.0])
"""Eyeball surface no painted eye covers (its back, seen past the lids)."""
IRISES = np.array([[98.0, 66.0, 44.0], [122.0, 96.0, 58.0], [84.0, 112.0, 138.0], [92.0, 110.0, 76.0]])
"""Brown, hazel, blue-grey, green; a head draws one."""
