"""Params of the ``acquire`` stage: the scan source and the simulated scanner."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from nphm_core.pipeline.params import Section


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
    scan_units: Literal["um", "mm", "cm", "m", "auto"] = Field(
        "mm",
        description="Units of the raw scans (synthetic and ict write mm); auto: estimated per scan from the "
        "size of its landmarks against the template face, and recorded in data/backproject.",
    )
    interior: Literal["drop", "keep"] = Field(
        "drop",
        description="Folder source: drop = geometry no ray from outside reaches (the teeth, tongue, eyeballs and "
        "mouth and eye sockets of modelled heads and rigs) is cut off the scan at acquire, so that the "
        "registration and sampling see what a scanner sees; keep = the scan as it is.",
    )
    clutter: Literal["drop", "keep"] = Field(
        "drop",
        description="Folder source: drop = pieces of the mesh wholly outside the largest piece's box grown by half "
        "its diagonal (a floor, furniture, background) are cut off at acquire; keep = the scan as it is.",
    )
    scanner: ScannerParams = Field(default_factory=ScannerParams, description="Simulated scanner.")


def resolve_path(root: Path, value: str) -> Path:
    """A params path: absolute as given, relative ones from the project root."""
    path = Path(value).expanduser()
    return path if path.is_absolute() else (root / path).resolve()
