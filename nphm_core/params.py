"""Typed, validated sections of ``params.yaml``.

Each stage validates the sections it reads into frozen pydantic models at start. An
unknown key, a wrong type or an out-of-range value raises :class:`ParamsError` with one
line naming the key (``render.width: Input should be greater than 0``). Field
descriptions double as the stages' ``--help`` text.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal, TypeVar

import pydantic
import yaml
from pydantic import BaseModel, ConfigDict, Field

from nphm_core.errors import ParamsError

SectionT = TypeVar("SectionT", bound="Section")


class Section(BaseModel):
    """Base of every params section: immutable, no unknown keys, no type coercion surprises."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)


class ExecutorParams(Section):
    workers: int = Field(2, ge=1, le=512, description="Local worker processes for per-scan stages (1 runs in-process).")
    scheduler: str | None = Field(
        None, description="Address of a Dask distributed scheduler (tcp://host:port); when set, scans run there."
    )


class BaseParams(Section):
    seed: int = Field(0, ge=0, description="Seed for every random choice in the pipeline.")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="Torch device; auto picks CUDA when present.")
    executor: ExecutorParams = Field(default_factory=ExecutorParams, description="Where per-scan work runs.")


class ScannerParams(Section):
    """The simulated scanner that turns model heads into raw scans (synthetic and ict sources)."""

    vertices: int = Field(60000, ge=2000, le=4_000_000, description="Target vertex count of each scan (paper: ~1.5M).")
    detail_mm: float = Field(
        0.1, ge=0.0, le=3.0, description="Amplitude of fine surface detail the model cannot express, mm."
    )
    noise_mm: float = Field(0.05, ge=0.0, le=2.0, description="Std of sensor noise along the normal, mm.")
    hair: bool = Field(True, description="Add a hair region (volume and colour) over the scalp.")
    hair_thickness_mm: float = Field(8.0, ge=0.0, le=40.0, description="Mean hair thickness over the scalp, mm.")
    holes: int = Field(6, ge=0, le=100, description="Random dropout holes per scan (besides unseen regions).")
    hole_radius_mm: float = Field(4.0, ge=0.0, le=30.0, description="Radius of each dropout hole, mm.")
    cameras: int = Field(
        7, ge=1, le=32, description="Scanner cameras on an arc in front; surface none of them sees is cut."
    )
    yaw_deg: float = Field(20.0, ge=0.0, le=90.0, description="Random head yaw in [-yaw_deg, yaw_deg].")
    pitch_deg: float = Field(10.0, ge=0.0, le=45.0, description="Random head pitch in [-pitch_deg, pitch_deg].")
    roll_deg: float = Field(3.0, ge=0.0, le=45.0, description="Random head roll in [-roll_deg, roll_deg].")
    translation_mm: float = Field(80.0, ge=0.0, le=5000.0, description="Random translation per axis in [-t, t], mm.")
    identity_std: float = Field(1.0, ge=0.0, le=3.0, description="Std of the random identity coefficients.")


class DataParams(Section):
    """The ``acquire`` stage: where scans come from."""

    source: Literal["synthetic", "ict", "folder"] = Field("synthetic", description="Scan source.")
    subjects: int = Field(8, ge=1, le=10000, description="Subjects to simulate (synthetic, ict).")
    expressions: list[str] = Field(
        default_factory=lambda: ["neutral_open", "smile", "brow_raise"],
        min_length=1,
        description="Named expressions per subject (synthetic, ict); the first should be neutral_open.",
    )
    ict_path: str = Field(
        "../shared/data/ict-facekit/ict_facekit_light.npz",
        description="ICT-FaceKit: the compact npz or a kit folder (FaceXModel layout); relative to the project root.",
    )
    root: str = Field("scans", description="Folder source: <root>/<subject>/<expression>/scan.ply|obj.")
    scan_units: Literal["mm", "cm", "m"] = Field(
        "mm", description="Units of the raw scans (synthetic and ict write mm)."
    )
    scanner: ScannerParams = Field(default_factory=ScannerParams, description="Simulated scanner.")


class RenderParams(Section):
    width: int = Field(640, ge=64, le=8192, description="Image width, px.")
    height: int = Field(640, ge=64, le=8192, description="Image height, px.")
    fov_deg: float = Field(25.0, gt=1.0, lt=120.0, description="Vertical field of view of the frontal camera.")
    margin: float = Field(
        1.15, ge=1.0, le=4.0, description="The head's bounding sphere fills the view up to this margin."
    )
    shading: float = Field(
        0.5, ge=0.0, le=1.0, description="Lambert shading mixed into vertex/texture colours (0: flat colour, 1: full)."
    )


class LandmarksParams(Section):
    detector: Literal["mediapipe", "dlib"] = Field("mediapipe", description="2D landmark detector.")
    min_confidence: float = Field(0.5, ge=0.0, le=1.0, description="Minimum face detection confidence.")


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


class FlameFitParams(Section):
    """The ``flame_fit`` stage: a FLAME-format model fitted jointly to a subject's scans."""

    shape_components: int = Field(
        40, ge=1, le=300, description="Identity components used (fewer than generated the data: a real approximation)."
    )
    scan_points: int = Field(20000, ge=500, le=2_000_000, description="Scan points sampled per scan for the data term.")
    rigid_iterations: int = Field(
        60, ge=0, le=5000, description="Warm-up steps on scale, rotation, translation (landmarks only)."
    )
    iterations: int = Field(250, ge=1, le=20000, description="Steps of the full fit.")
    learning_rate: float = Field(0.02, gt=0.0, le=1.0, description="Adam step size.")
    correspondence_every: int = Field(
        10, ge=1, le=1000, description="Recompute nearest scan points every this many steps."
    )
    landmark_weight: float = Field(0.1, ge=0.0, description="Weight of the landmark L1 term (mm).")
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


class SplitParams(Section):
    """Which subjects training never sees (the evaluation issue fits models to them)."""

    held_out: int = Field(
        2, ge=0, le=10000, description="The last N subjects (sorted ids) are held out from every training stage."
    )


class SampleSdfParams(Section):
    """Identity and expression supervision sampled per training subject."""

    canonical_expression: str = Field(
        "neutral_open", description="Expression whose scan defines the identity (paper: open-mouth neutral)."
    )
    face_points: int = Field(
        100000,
        ge=100,
        le=100_000_000,
        description="Surface points with normals on the face region of the canonical scan.",
    )
    non_face_points: int = Field(
        25000, ge=100, le=100_000_000, description="Surface points with normals elsewhere on the canonical scan."
    )
    face_distance_mm: float = Field(
        10.0,
        gt=0.0,
        le=200.0,
        description="A scan point within this distance of the registration's face region counts as face, mm.",
    )
    pairs_per_scan: int = Field(
        20000,
        ge=100,
        le=100_000_000,
        description="(neutral, posed) point pairs per expression scan, half sampled on each registration.",
    )
    normal_offsets: list[float] = Field(
        default_factory=lambda: [0.01, 0.002],
        min_length=1,
        description="Stds of the offsets along the normal of the pair points, NPHM units (half the pairs each).",
    )
    held_back_share: float = Field(
        0.1, ge=0.0, lt=0.9, description="Share of each scan's pairs kept out of training for the expression metric."
    )


class IdentityModelParams(Section):
    """Architecture of an identity SDF network (paper sec. 4.1; NPM is anchors: 1)."""

    anchors: int = Field(
        39, ge=1, le=400, description="K local anchors (1: NPM, the global member alone; otherwise >= 3)."
    )
    symmetric: bool = Field(
        True, description="Mirror pairs share one member MLP (the second sees mirrored coordinates)."
    )
    face_density: float = Field(
        1.5, ge=1.0, le=10.0, description="How much denser anchors are on the face than elsewhere."
    )
    global_dim: int = Field(64, ge=1, le=4096, description="Size of the global code z_glob.")
    local_dim: int = Field(32, ge=1, le=4096, description="Size of each member's local code.")
    hidden: int = Field(200, ge=4, le=4096, description="Width of each member MLP.")
    layers: int = Field(4, ge=2, le=16, description="Hidden layers of each member MLP.")
    skip_layer: int = Field(2, ge=1, le=15, description="Hidden layer that re-reads the input.")
    pos_hidden: int = Field(256, ge=4, le=4096, description="Width of MLP_pos (anchor positions from z_glob).")
    blend_scale: float = Field(
        0.01, gt=0.0, le=10.0, description="Blend weight exp(-d^2 / blend_scale), d in NPHM units."
    )
    global_distance_sq: float = Field(
        0.2, gt=0.0, le=100.0, description="The global member's constant weight is exp(-this / blend_scale)."
    )
    sparse_threshold: float = Field(
        1e-4, ge=0.0, lt=0.5, description="Members whose blend weight at a point is below this are not evaluated there."
    )

    @pydantic.model_validator(mode="after")
    def _check(self) -> "IdentityModelParams":
        if self.anchors == 2:
            raise ValueError("anchors must be 1 (NPM) or at least 3")
        if self.skip_layer >= self.layers:
            raise ValueError("skip_layer must be below layers")
        return self


class ExpressionModelParams(Section):
    """Architecture of the forward deformation network (paper sec. 4.2)."""

    expression_dim: int = Field(200, ge=1, le=4096, description="Size of each scan's expression code z_ex.")
    identity_dim: int = Field(32, ge=1, le=4096, description="Size of the compressed identity W (z_id, anchors).")
    hidden: int = Field(512, ge=4, le=8192, description="Width of the deformation MLP.")
    layers: int = Field(6, ge=2, le=16, description="Hidden layers of the deformation MLP.")
    skip_layer: int = Field(3, ge=1, le=15, description="Hidden layer that re-reads the input.")

    @pydantic.model_validator(mode="after")
    def _check(self) -> "ExpressionModelParams":
        if self.skip_layer >= self.layers:
            raise ValueError("skip_layer must be below layers")
        return self


class ModelParams(Section):
    """One neural head model: its identity and expression networks."""

    identity: IdentityModelParams = Field(default_factory=IdentityModelParams, description="Identity SDF network.")
    expression: ExpressionModelParams = Field(
        default_factory=ExpressionModelParams, description="Expression deformation network."
    )


class IdentityLossWeights(Section):
    surface: float = Field(2.0, ge=0.0, description="|SDF| on surface points.")
    normals: float = Field(0.3, ge=0.0, description="1 - cos(SDF gradient, scan normal) on surface points.")
    eikonal: float = Field(0.1, ge=0.0, description="(|gradient| - 1)^2 on surface, near and space points.")
    off_surface: float = Field(0.01, ge=0.0, description="exp(-off_surface_alpha |SDF|) on space points.")
    anchors: float = Field(7.5, ge=0.0, description="Squared error of predicted anchors against the registration's.")
    symmetry: float = Field(0.01, ge=0.0, description="Squared difference of the local codes of mirror partners.")
    code: float = Field(0.01, ge=0.0, description="Squared norm of each subject's code.")


class OptimiserParams(Section):
    steps: int = Field(
        2000, ge=1, le=10_000_000, description="Optimisation steps (one batch of subjects or scans each)."
    )
    learning_rate: float = Field(5e-4, gt=0.0, le=1.0, description="AdamW learning rate of the network weights.")
    weight_decay: float = Field(0.01, ge=0.0, le=1.0, description="AdamW weight decay of the network weights.")
    code_learning_rate: float = Field(1e-3, gt=0.0, le=1.0, description="SparseAdam learning rate of the latent codes.")
    halve_every: int = Field(1000, ge=1, description="Both learning rates halve every this many steps.")
    grad_clip: float = Field(0.1, gt=0.0, description="Max gradient norm of the network weights.")
    code_init_std: float = Field(0.1, gt=0.0, description="Codes start ~ N(0, code_init_std / sqrt(code size)).")
    code_max_norm: float = Field(1.0, gt=0.0, description="Codes are projected to this norm after each step.")
    checkpoint_every: int = Field(
        200, ge=1, description="Steps between checkpoints (a killed run resumes from the last)."
    )
    log_every: int = Field(10, ge=1, description="Steps between logged loss values (DVCLive).")
    processes: int = Field(
        1,
        ge=1,
        le=512,
        description="torchrun processes (DDP: gloo on CPU, NCCL on GPU); the global batch is split among them.",
    )


class TrainIdentityParams(Section):
    """Auto-decoder training of an identity network and per-subject codes."""

    optimiser: OptimiserParams = Field(
        default_factory=OptimiserParams, description="Schedule, optimisers and checkpoints."
    )
    batch_subjects: int = Field(
        4, ge=1, le=4096, description="Subjects per step (global batch; divisible by processes)."
    )
    face_points: int = Field(750, ge=1, description="Face surface points per subject per step.")
    non_face_points: int = Field(250, ge=1, description="Non-face surface points per subject per step.")
    space_points: int = Field(
        250, ge=1, description="Uniform points in the bounding box per subject per step (eikonal, off-surface)."
    )
    near_std: float = Field(
        0.01, gt=0.0, description="Near-surface points = surface points + N(0, near_std), NPHM units."
    )
    off_surface_alpha: float = Field(10.0, gt=0.0, description="Sharpness of the off-surface term exp(-alpha |SDF|).")
    weights: IdentityLossWeights = Field(
        default_factory=IdentityLossWeights, description="Loss weights (reference values)."
    )
    mesh_resolution: int = Field(
        129, ge=9, le=1025, description="Marching-cubes lattice points per axis for reconstructions and metrics."
    )
    metric_points: int = Field(50000, ge=1000, description="Points sampled on each surface for the Chamfer metric.")
    previews: int = Field(4, ge=0, le=64, description="Training reconstructions and random samples rendered to PNG.")


class TrainExpressionParams(Section):
    """Training of an expression network and per-scan codes, identity frozen."""

    optimiser: OptimiserParams = Field(
        default_factory=OptimiserParams, description="Schedule, optimisers and checkpoints."
    )
    batch_scans: int = Field(8, ge=1, le=4096, description="Scans per step (global batch; divisible by processes).")
    pairs: int = Field(1000, ge=1, description="Correspondence pairs per scan per step.")
    correspondence_weight: float = Field(100.0, ge=0.0, description="Weight of the squared correspondence error.")
    code_weight: float = Field(5e-5, ge=0.0, description="Weight of the squared norm of each expression code.")


class TrainPcaParams(Section):
    """Global and local PCA baselines fitted to the training registrations."""

    identity_components: int = Field(100, ge=1, description="Identity components (capped at training subjects - 1).")
    expression_components: int = Field(100, ge=1, description="Expression components (capped at expression scans - 1).")
    local_components: int = Field(10, ge=1, description="Components per region of the local PCA.")
    coverage: float = Field(
        1e-3, gt=0.0, lt=1.0, description="A region covers the vertices where its blend weight is at least this."
    )


class TunePcaParams(Section):
    """Choosing the ridge weight of the PCA fits on validation subjects, never on held-out ones."""

    validation_subjects: int = Field(
        2, ge=1, description="The last N training subjects, left out of the PCA refit and fitted at every weight."
    )
    regularisation_grid: list[float] = Field(
        default_factory=lambda: [0.01, 0.1, 1.0, 10.0, 100.0],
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
    learning_rate: float = Field(
        0.01, gt=0.0, description="Adam learning rate of the neural fits (halved at 50, 75, 90% of the steps)."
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
        0, ge=0, description="Points per neural fit step, a fresh random subset each step; 0 uses all of them."
    )
    linear_iterations: int = Field(15, ge=1, description="Correspondence rounds of the PCA fits.")
    linear_landmark_weight: float = Field(
        1.0, ge=0.0, description="Landmark weight of the PCA fits (relative to the mean point term)."
    )
    cutoff_mm: float = Field(10.0, gt=0.0, description="PCA fits ignore point pairs farther apart than this, mm.")


class EvaluateParams(Section):
    """Fitting every model to a single frontal depth map of each held-out scan (paper sec. 5)."""

    methods: list[Literal["nphm", "npm", "global_pca", "local_pca", "flame"]] = Field(
        default_factory=lambda: ["nphm", "npm", "global_pca", "local_pca", "flame"],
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
    def _check(self) -> "EvaluateParams":
        if self.min_points > self.points:
            raise ValueError("min_points must not exceed points")
        return self


def load_params_file(path: Path | str) -> dict:
    """Read ``params.yaml`` into a plain dict, with a one-line error on YAML problems."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise ParamsError(f"{path}: cannot read params ({' '.join(str(error).split())})") from error
    if not isinstance(data, dict):
        raise ParamsError(f"{path}: expected a mapping of sections at the top level")
    return data


def parse_section(params: dict, name: str, model: type[SectionT]) -> SectionT:
    """Validate ``params[name]`` into ``model``; a missing section takes the defaults."""
    raw = params.get(name, {})
    if raw is None:
        raw = {}
    try:
        return model.model_validate(raw)
    except pydantic.ValidationError as error:
        first = error.errors()[0]
        key = ".".join(str(part) for part in (name, *first["loc"]))
        got = first.get("input")
        shown = "" if isinstance(got, dict) else f" (got {got!r})"
        message = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
        raise ParamsError(f"params: {key}: {message}{shown}") from None


def describe_section(name: str, model: type[Section], indent: str = "  ") -> str:
    """Human-readable list of a section's keys, types, defaults and descriptions (for --help)."""
    lines = [f"{name}:"]
    for field_name, info in model.model_fields.items():
        annotation = info.annotation
        nested = isinstance(annotation, type) and issubclass(annotation, Section)
        if nested:
            lines.append(indent + describe_section(field_name, annotation, indent + "  ").replace("\n", "\n" + indent))
            continue
        default = info.get_default(call_default_factory=True)
        type_name = getattr(annotation, "__name__", str(annotation)).replace("typing.", "")
        lines.append(f"{indent}{field_name} ({type_name}, default {default!r}): {info.description}")
    return "\n".join(lines)
