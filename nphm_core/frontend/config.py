"""Params of the front-half stages: landmarks, back-projection, rigid alignment."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from nphm_core.pipeline.params import Section


class LandmarksParams(Section):
    detector: Literal["mediapipe", "dlib"] = Field("mediapipe", description="2D landmark detector.")
    min_confidence: float = Field(0.5, ge=0.0, le=1.0, description="Minimum face detection confidence.")
    retry: bool = Field(
        True,
        description="When the frontal colour render shows no confident face, try colourless shaded views "
        "from the six axis directions, each at four quarter turns, and keep the most confident.",
    )
    confident: float = Field(
        0.75, ge=0.0, le=1.0, description="Keep the frontal colour detection without retrying at this confidence or more."
    )
    mirror: bool = Field(
        True,
        description="Also detect on each view mirrored left to right and average every landmark with its "
        "mirror partner's: the detector's leaning to one side of the face cancels.",
    )
    calibration_heads: int = Field(
        8,
        ge=0,
        le=64,
        description="Heads of the template (its mean face, then identities drawn at N(0, 1)) rendered with and "
        "without colours to measure the detector's offset from the template's own landmarks; backproject takes "
        "it off every scan's landmarks. 0 = no correction.",
    )


class BackprojectParams(Section):
    max_incidence_deg: float = Field(
        80.0, gt=0.0, le=90.0, description="Drop a landmark whose surface normal is this far from the viewing ray."
    )
    max_depth_jump_mm: float = Field(
        8.0, gt=0.0, description="Drop a landmark next to a depth discontinuity larger than this (silhouette), mm."
    )
    edge_window_px: int = Field(2, ge=1, le=20, description="Half-size of the window checked for depth jumps, px.")


class LandmarkGroupWeights(Section):
    """Weight of each iBUG group in the similarity fit: expressions move brows and mouth."""

    brows: float = Field(0.3, ge=0.0, description="iBUG 17-26.")
    nose: float = Field(1.0, ge=0.0, description="iBUG 27-35.")
    eyes: float = Field(1.0, ge=0.0, description="iBUG 36-47.")
    mouth: float = Field(0.3, ge=0.0, description="iBUG 48-64 (the jaw opens in the canonical expression).")


class RigidAlignParams(Section):
    iterations: int = Field(10, ge=1, le=100, description="Rounds of estimate / reject outliers / re-estimate.")
    inlier_mm: float = Field(
        8.0, gt=0.0, description="Residual (canonical frame, mm) beyond which a landmark is an outlier."
    )
    min_inliers: int = Field(8, ge=3, le=68, description="Fail the scan when fewer landmarks survive.")
    weights: LandmarkGroupWeights = Field(
        default_factory=LandmarkGroupWeights, description="Per-group landmark weights."
    )
