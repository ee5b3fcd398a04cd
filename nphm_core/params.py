"""Typed, validated sections of ``params.yaml``.

Each stage validates the sections it reads into frozen pydantic models at start. An
unknown key, a wrong type or an out-of-range value raises :class:`ParamsError` with one
line naming the key (``render.width: Input should be greater than 0``). Field
descriptions double as the stages' ``--help`` text.
"""
from __future__ import annotations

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
    detail_mm: float = Field(0.1, ge=0.0, le=3.0, description="Amplitude of fine surface detail the model cannot express, mm.")
    noise_mm: float = Field(0.05, ge=0.0, le=2.0, description="Std of sensor noise along the normal, mm.")
    hair: bool = Field(True, description="Add a hair region (volume and colour) over the scalp.")
    hair_thickness_mm: float = Field(8.0, ge=0.0, le=40.0, description="Mean hair thickness over the scalp, mm.")
    holes: int = Field(6, ge=0, le=100, description="Random dropout holes per scan (besides unseen regions).")
    hole_radius_mm: float = Field(4.0, ge=0.0, le=30.0, description="Radius of each dropout hole, mm.")
    cameras: int = Field(7, ge=1, le=32, description="Scanner cameras on an arc in front; surface none of them sees is cut.")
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
    scan_units: Literal["mm", "cm", "m"] = Field("mm", description="Units of the raw scans (synthetic and ict write mm).")
    scanner: ScannerParams = Field(default_factory=ScannerParams, description="Simulated scanner.")


class RenderParams(Section):
    width: int = Field(640, ge=64, le=8192, description="Image width, px.")
    height: int = Field(640, ge=64, le=8192, description="Image height, px.")
    fov_deg: float = Field(25.0, gt=1.0, lt=120.0, description="Vertical field of view of the frontal camera.")
    margin: float = Field(1.15, ge=1.0, le=4.0, description="The head's bounding sphere fills the view up to this margin.")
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
    weights: LandmarkGroupWeights = Field(default_factory=LandmarkGroupWeights, description="Per-group landmark weights.")


class FlameFitParams(Section):
    """The ``flame_fit`` stage: a FLAME-format model fitted jointly to a subject's scans."""

    shape_components: int = Field(
        40, ge=1, le=300, description="Identity components used (fewer than generated the data: a real approximation)."
    )
    scan_points: int = Field(20000, ge=500, le=2_000_000, description="Scan points sampled per scan for the data term.")
    rigid_iterations: int = Field(60, ge=0, le=5000, description="Warm-up steps on scale, rotation, translation (landmarks only).")
    iterations: int = Field(250, ge=1, le=20000, description="Steps of the full fit.")
    learning_rate: float = Field(0.02, gt=0.0, le=1.0, description="Adam step size.")
    correspondence_every: int = Field(10, ge=1, le=1000, description="Recompute nearest scan points every this many steps.")
    landmark_weight: float = Field(0.1, ge=0.0, description="Weight of the landmark L1 term (mm).")
    data_weight: float = Field(1.0, ge=0.0, description="Weight of the point-to-plane term (mm).")
    cutoff_mm: float = Field(5.0, gt=0.0, description="Model-scan pairs farther apart than this are ignored (hair, holes).")
    robust_mm: float = Field(1.0, gt=0.0, description="Scale of the Geman-McClure penalty on point-to-plane distances.")
    shape_regularisation: float = Field(1e-3, ge=0.0, description="Weight of ||identity||^2.")
    expression_regularisation: float = Field(1e-3, ge=0.0, description="Weight of ||expression||^2 per scan.")
    jaw_regularisation: float = Field(1e-2, ge=0.0, description="Weight of ||jaw pose||^2 per scan (radians).")
    max_landmark_error_mm: float = Field(20.0, gt=0.0, description="A fit whose mean landmark error ends above this failed.")
    anneal: float = Field(3.0, ge=1.0, le=20.0, description="Cut-off and robust scale start this many times wider, then shrink.")
    hair_mask: Literal["colour", "none"] = Field(
        "colour", description="Keep hair and non-skin out of the data terms: colour = segmented on the frontal render."
    )
    hair_colour_distance: float = Field(4.0, gt=0.0, description="Lab Mahalanobis distance from skin beyond which a pixel is not skin.")


class ArapRefineParams(Section):
    """The ``arap_refine`` stage: per-vertex offsets with ARAP rotations on an upsampled face."""

    subdivisions: int = Field(
        1, ge=0, le=3,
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
    anneal: float = Field(3.0, ge=1.0, le=20.0, description="Cut-off and robust scale start this many times wider, then shrink.")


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
