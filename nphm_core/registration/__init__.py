"""Registration: the FLAME-format fit across a subject's scans, hair masks, ARAP refinement."""
