"""Units of the NPHM canonical frame.

The canonical frame is FLAME's (metres, +y up, +z out of the face, +x towards the
subject's left) scaled by :data:`NPHM_UNITS_PER_METRE`; metrics are reported in mm.
"""
from __future__ import annotations

MM_PER_METRE = 1000.0

MM_PER_UNIT = {"um": 0.001, "mm": 1.0, "cm": 10.0, "m": MM_PER_METRE}
"""Millimetres per unit of each ``data.scan_units`` a scan can be in."""

NPHM_UNITS_PER_METRE = 4.0
"""NPHM canonical frame = FLAME frame x 4 (1 unit = 0.25 m)."""

MM_PER_CANONICAL_UNIT = MM_PER_METRE / NPHM_UNITS_PER_METRE
"""Millimetres per NPHM unit."""
