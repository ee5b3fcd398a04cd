"""NPHM pipeline library, one package per part of the pipeline (no CLI code).

Layers, bottom to top (a package imports only the ones below it): ``geometry``,
``core``, ``sources``, ``frontend``, ``registration``, ``models``, ``evaluation``."""
