"""NPHM pipeline library, one package per part of the pipeline (no CLI code).

Layers, bottom to top (a package imports only the ones below it): ``geometry``,
``core``, ``sources``, ``frontend``, ``registration``, ``models``, ``evaluation``, ``api``.
``LAYERS`` is that list; ``tests/test_architecture.py`` checks the imports, this docstring
and the README against it."""

LAYERS = ("geometry", "core", "sources", "frontend", "registration", "models", "evaluation", "api")
"""Bottom to top: pure geometry ops; the house (layout, params, runner, formats, previews);
scan sources; the front half (render, landmarks, back-projection, rigid alignment);
registration (FLAME-format fit, hair, ARAP); the models and their training; evaluation;
the public API that uses a trained model."""
