"""The procedural head model in FLAME's format (see the package docstring)."""
from __future__ import annotations

import numpy as np

from nphm_core.scans.morphable import MorphableModel
from nphm_core.sources.synthetic_head.albedo import paint_albedo
from nphm_core.sources.synthetic_head.expression_basis import expression_fields
from nphm_core.sources.synthetic_head.identity_basis import identity_basis
from nphm_core.sources.synthetic_head.landmarks import landmark_embedding
from nphm_core.sources.synthetic_head.rig import jaw_correctives, jaw_skinning_weight, joint_regressor, skinning_weights
from nphm_core.sources.synthetic_head.surface import assemble_mesh, region_of_vertices

# The model.


def build_synthetic_head_model(seed: int = 0, num_shape: int = 100) -> MorphableModel:
    """Build the procedural head model in FLAME's format (see the module docstring).

    Args:
        seed: seeds the random identity components, the skin variation and the iris
            colour; the template, rig, expressions and landmarks do not depend on it.
        num_shape: number of identity components S (at least 1).

    Returns:
        A :class:`MorphableModel` in the FLAME frame (metres, x = 0 the symmetry plane,
        vertex centroid at the origin in y and z): v_template (V, 3) float64 with V about
        13.6k (head surface, then the left and the right eyeball), faces (F, 3) int64,
        shapedirs (V, 3, S + E) float64 (identity on an N(0, 1) scale, then E expression
        blendshapes at weight 1), posedirs (V, 3, 36) float64 (a jaw-opening corrective
        only), j_regressor (5, V) csr, weights (V, 5) float64, kintree_parents
        [-1, 0, 1, 1, 1], landmark_faces (68,) int64, landmark_bary (68, 3) float64,
        expression_names (E names, sorted), vertex_colors (V, 3) uint8, vertex_regions
        (V,) uint8. Jaw opening is a positive rotation about x (pose[6] > 0).
    """
    if num_shape < 1:
        raise ValueError(f"num_shape must be at least 1, got {num_shape}")
    rng = np.random.default_rng(seed)
    vertices, faces, parts = assemble_mesh()
    regions = region_of_vertices(vertices, parts)
    jaw_weight = jaw_skinning_weight(vertices, parts)
    expressions = expression_fields(vertices, parts, jaw_weight)
    identity = identity_basis(vertices, faces, parts, rng, num_shape)
    landmark_faces, landmark_bary = landmark_embedding(vertices, faces, regions, parts)
    colours = paint_albedo(vertices, regions, parts, rng)
    # Centre on the vertex centroid in y and z only, so x = 0 stays the symmetry plane.
    centroid = vertices.mean(axis=0) * np.array([0.0, 1.0, 1.0])
    return MorphableModel(
        v_template=vertices - centroid,
        faces=faces,
        shapedirs=np.concatenate([identity, np.stack(list(expressions.values()), axis=2)], axis=2),
        num_shape=num_shape,
        posedirs=jaw_correctives(vertices, jaw_weight),
        j_regressor=joint_regressor(vertices, regions, parts),
        weights=skinning_weights(vertices, parts, jaw_weight),
        kintree_parents=np.array([-1, 0, 1, 1, 1], dtype=np.int64),
        landmark_faces=landmark_faces,
        landmark_bary=landmark_bary,
        expression_names=list(expressions),
        vertex_colors=colours,
        vertex_regions=regions,
    )
