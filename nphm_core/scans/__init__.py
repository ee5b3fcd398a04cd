"""Scans and the head formats around them: scan I/O and cleanup, the canonical frame, the
FLAME-format morphable model and its pickle, renders, previews, the 3D viewer, the
subject split."""
