"""NPHM pipeline library, one package per part of the pipeline (no CLI code).

Layers, bottom to top (a package imports only the ones below it): ``pipeline``,
``geometry``, ``scans``, ``sources``, ``frontend``, ``registration``, ``models``, ``evaluation``, ``api``.
``LAYERS`` is that list; ``tests/test_architecture.py`` checks the imports, this docstring
and the README against it."""

LAYERS = ("pipeline", "geometry", "scans", "sources", "frontend", "registration", "models", "evaluation", "api")
"""Bottom to top: the plumbing (artifact layout, params, runner, atomic writes, processes);
pure geometry ops; scans and head formats (scan I/O, canonical frame, FLAME-format model,
renders, previews, viewer); scan sources; the front half (render, landmarks, back-projection, rigid alignment);
registration (FLAME-format fit, hair, ARAP); the models and their training; evaluation;
the public API that uses a trained model."""
