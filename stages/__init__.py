"""Thin CLIs, one per DVC stage: parse params, map over scans, call nphm_core."""
