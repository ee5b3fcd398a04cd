"""NPHM pipeline library: geometry, models, scan sources and I/O (no CLI code)."""
