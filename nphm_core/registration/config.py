"""Params of the registration stages: the FLAME-format fit and the ARAP refinement."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from nphm_core.pipeline.params import Section


class FlameFitParams(Section):
    """The ``flame_fit`` stage: a FLAME-format model fitted jointly to a subject's scans."""

    shape_components: int = Field(
        40, ge=1, le=300, description="Identity components used (fewer than generated the data: a real approximation)."
    )
    scan_points: int = Field(20000, ge=500, le=2_000_000, description="Scan points sampled per scan for the data term.")
    rigid_iterations: int = Field(
        60, ge=0, le=5000, description="Warm-up steps on scale, rotation, translation (landmarks only)."
    )
    iterations: int = Field(
        500,
        ge=1,
        le=20000,
        description="Steps of the full fit. Adam moves a coefficient about learning_rate per step, and a head two "
        "standard deviations from the mean needs coefficients of 4-6: 250 steps stopped short of them "
        "(bench.identity_spread).",
    )
    learning_rate: float = Field(0.02, gt=0.0, le=1.0, description="Adam step size.")
    correspondence_every: int = Field(
        10, ge=1, le=1000, description="Recompute nearest scan points every this many steps."
    )
    landmark_weight: float = Field(
        0.03,
        ge=0.0,
        description="Weight of the landmark L1 term (mm). Detected landmarks carry a few mm of bias that grows with how "
        "unusual the face is; 0.1 pulled the surface towards it (bench.identity_spread).",
    )
    data_weight: float = Field(1.0, ge=0.0, description="Weight of the point-to-plane term (mm).")
    cutoff_mm: float = Field(
        5.0, gt=0.0, description="Model-scan pairs farther apart than this are ignored (hair, holes)."
    )
    robust_mm: float = Field(1.0, gt=0.0, description="Scale of the Geman-McClure penalty on point-to-plane distances.")
    shape_regularisation: float = Field(1e-3, ge=0.0, description="Weight of ||identity||^2.")
    expression_regularisation: float = Field(1e-3, ge=0.0, description="Weight of ||expression||^2 per scan.")
    jaw_regularisation: float = Field(1e-2, ge=0.0, description="Weight of ||jaw pose||^2 per scan (radians).")
    max_landmark_error_mm: float = Field(
        20.0, gt=0.0, description="A fit whose mean landmark error ends above this failed."
    )
    anneal: float = Field(
        3.0, ge=1.0, le=20.0, description="Cut-off and robust scale start this many times wider, then shrink."
    )
    hair_mask: Literal["colour", "none"] = Field(
        "colour", description="Keep hair and non-skin out of the data terms: colour = segmented on the frontal render."
    )
    hair_colour_distance: float = Field(
        4.0, gt=0.0, description="Lab Mahalanobis distance from skin beyond which a pixel is not skin."
    )


class ArapRefineParams(Section):
    """The ``arap_refine`` stage: per-vertex offsets with ARAP rotations on an upsampled face."""

    subdivisions: int = Field(
        1,
        ge=0,
        le=3,
        description="1-to-4 subdivisions of the face region (paper: 2 on FLAME's 5k vertices, ~33k; "
        "the project's templates have 13-15k, so 1 gives ~30k).",
    )
    scan_points: int = Field(60000, ge=500, le=4_000_000, description="Scan points sampled for the data term.")
    rounds: int = Field(8, ge=1, le=200, description="Rounds of (correspondences, rotations) then L-BFGS.")
    lbfgs_iterations: int = Field(15, ge=1, le=500, description="L-BFGS iterations per round.")
    data_weight: float = Field(1.0, ge=0.0, description="Weight of the point-to-plane term (mm).")
    landmark_weight: float = Field(0.01, ge=0.0, description="Weight of the landmark L1 term (mm).")
    arap_weight: float = Field(1.0, ge=0.0, description="Weight of the ARAP term (mean squared mm per edge).")
    cutoff_mm: float = Field(3.0, gt=0.0, description="Registration-scan pairs farther apart are ignored.")
    robust_mm: float = Field(0.5, gt=0.0, description="Scale of the Geman-McClure penalty.")
    anneal: float = Field(
        3.0, ge=1.0, le=20.0, description="Cut-off and robust scale start this many times wider, then shrink."
    )
