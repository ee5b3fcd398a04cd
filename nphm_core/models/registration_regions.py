"""Regions of the registration topology's vertices and triangles that the models use: where
anchors may sit, and the outer surface a mesh baseline's metrics sample."""

from __future__ import annotations

import numpy as np

from nphm_core.pipeline.layout import Layout
from nphm_core.scans.morphable import Region, template_model


def registration_regions(layout: Layout, vertex_count: int) -> np.ndarray:
    """(V,) uint8 :class:`Region` of each registration vertex: the template model's labels,
    FACE for the vertices the upsampling added beyond them (they lie on the face)."""
    regions = np.full(vertex_count, Region.FACE, dtype=np.uint8)
    model_regions = template_model(layout).vertex_regions
    if model_regions is not None:
        regions[: len(model_regions)] = model_regions
    return regions


def anchor_regions(layout: Layout, vertex_count: int) -> tuple[np.ndarray, np.ndarray]:
    """(eligible, face): (V,) bool over the registration vertices; anchors sit on the outer
    surface (no mouth or eye interior), denser on the face region."""
    topology = np.load(layout.registration_topology())
    eligible = np.isin(registration_regions(layout, vertex_count), [Region.FACE, Region.HEAD, Region.NECK])
    return eligible, topology["face_mask"] & eligible


def outer_faces(layout: Layout, faces: np.ndarray) -> np.ndarray:
    """(F,) bool: registration triangles on the outer surface (not the mouth interior,
    which no scanner sees), the part of a mesh baseline that metrics sample."""
    regions = registration_regions(layout, int(faces.max()) + 1)
    visible = np.isin(regions, [Region.FACE, Region.HEAD, Region.NECK, Region.EYE])
    return visible[faces].all(axis=1)
