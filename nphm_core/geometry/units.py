"""Units of the NPHM canonical frame.

The canonical frame is FLAME's (metres, +y up, +z out of the face, +x towards the
subject's left) scaled by :data:`NPHM_UNITS_PER_METRE`; metrics are reported in mm.
"""
from __future__ import annotations

NPHM_UNITS_PER_METRE = 4.0
"""NPHM canonical frame = FLAME frame x 4 (1 unit = 0.25 m)."""

MM_PER_CANONICAL_UNIT = 1000.0 / NPHM_UNITS_PER_METRE
"""Millimetres per NPHM unit."""
