"""Params of the evaluation stages: PCA ridge tuning and the depth-map fits of held-out scans."""

from __future__ import annotations

import math
from typing import Literal, get_args

import pydantic
from pydantic import Field

from nphm_core.pipeline.params import Section


class TunePcaParams(Section):
    """Choosing the ridge weight of the PCA fits on validation subjects, never on held-out ones."""

    validation_subjects: int = Field(
        2, ge=1, description="The last N training subjects, left out of the PCA refit and fitted at every weight."
    )
    regularisation_grid: list[float] = Field(
        default_factory=lambda: [0.01, 0.1, 1.0, 10.0, 100.0, 1000.0],
        min_length=1,
        description="Candidate ridge weights, mm^2 per squared coefficient (coefficients ~N(0, 1)).",
    )
    metric_points: int = Field(50000, ge=1000, description="Points sampled on each surface for the validation Chamfer.")

    @pydantic.field_validator("regularisation_grid")
    @classmethod
    def _non_negative(cls, grid: list[float]) -> list[float]:
        if any(not (math.isfinite(weight) and weight >= 0) for weight in grid):
            raise ValueError(f"weights must be finite and non-negative, got {grid}")
        return sorted(set(grid))


class EvaluateFitParams(Section):
    """Fitting of every method to the depth points of one held-out scan."""

    identity_steps: int = Field(200, ge=1, description="Adam steps of the neural identity fit (paper ~1000).")
    expression_steps: int = Field(100, ge=1, description="Adam steps of the neural expression fit.")
    learning_rate: float = Field(0.01, gt=0.0, description="Adam learning rate of the neural fits.")
    halve_at: list[float] = Field(
        default_factory=lambda: [0.5, 0.75, 0.9],
        description="Fractions of the steps, each in (0, 1), after which the neural fits' learning rate halves.",
    )
    global_regularisation: float = Field(0.01, ge=0.0, description="Weight of ||z_glob||^2 in the identity fit.")
    local_regularisation: float = Field(0.01, ge=0.0, description="Weight of ||z_local||^2 in the identity fit.")
    symmetry_regularisation: float = Field(
        0.01, ge=0.0, description="Weight of the mirror-partner code difference in the identity fit."
    )
    expression_regularisation: float = Field(1e-4, ge=0.0, description="Weight of ||z_ex||^2 in the expression fit.")
    root_iterations: int = Field(
        2, ge=1, description="Newton iterations of the canonical-correspondence search per step (warm-started)."
    )
    batch_points: int = Field(
        2500, ge=0, description="Points per neural fit step, a fresh random subset each step; 0 uses all of them."
    )
    linear_iterations: int = Field(15, ge=1, description="Correspondence rounds of the PCA fits.")
    linear_landmark_weight: float = Field(
        1.0, ge=0.0, description="Landmark weight of the PCA fits (relative to the mean point term)."
    )
    cutoff_mm: float = Field(10.0, gt=0.0, description="PCA fits ignore point pairs farther apart than this, mm.")

    @pydantic.field_validator("halve_at")
    @classmethod
    def _fractions(cls, fractions: list[float]) -> list[float]:
        if not all(0.0 < fraction < 1.0 for fraction in fractions):
            raise ValueError(f"fractions must lie in (0, 1), got {fractions}")
        return fractions


Method = Literal["nphm", "npm", "imface", "global_pca", "local_pca", "flame"]
METHODS: tuple[str, ...] = get_args(Method)
"""Every method ``evaluate`` can fit, each with its headline metrics file."""


class EvaluateParams(Section):
    """Fitting every model to a single frontal depth map of each held-out scan (paper sec. 5)."""

    methods: list[Method] = Field(
        default_factory=lambda: list(METHODS),
        min_length=1,
        description="Methods to fit and compare.",
    )
    depth_size: int = Field(512, ge=64, le=4096, description="Width and height of the frontal depth map, px.")
    fov_deg: float = Field(25.0, gt=1.0, lt=120.0, description="Field of view of the depth camera.")
    max_incidence_deg: float = Field(
        80.0, gt=0.0, le=90.0, description="Depth pixels seen at a grazing angle beyond this are dropped."
    )
    points: int = Field(5000, ge=10, description="Points sampled from the valid depth pixels (paper: 5000).")
    noise_mm: float = Field(0.0, ge=0.0, le=20.0, description="Std of Gaussian noise added to the input points, mm.")
    min_points: int = Field(
        1000, ge=1, description="A scan with fewer valid depth points than this is reported as failed."
    )
    metric_points: int = Field(
        250000, ge=1000, description="Points sampled on each surface for the metrics (paper ~250k)."
    )
    mesh_resolution: int = Field(
        129, ge=9, le=1025, description="Marching-cubes lattice points per axis of the neural reconstructions."
    )
    fit: EvaluateFitParams = Field(default_factory=EvaluateFitParams, description="Fitting settings.")

    @pydantic.model_validator(mode="after")
    def _check(self) -> EvaluateParams:
        if self.min_points > self.points:
            raise ValueError("min_points must not exceed points")
        return self
