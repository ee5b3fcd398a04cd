"""The ``acquire`` stage's work: bring scans into ``data/acquire`` from one of three sources.

- ``synthetic``: the procedural head model (built by this project) through the scanner.
- ``ict``: ICT-FaceKit Light through the same scanner.
- ``folder``: a user's scans, ``<root>/<subject>/<expression>/scan.ply|obj``.

Every source writes the same artifacts: ``scan.ply`` per scan (scanner frame and units,
vertex colours) and one FLAME-format template model whose mean face defines the
canonical frame. Simulated sources also write ground truth, apart from the scans.
"""
from __future__ import annotations

import dataclasses
import logging
import shutil
from pathlib import Path

import numpy as np

from nphm_core.core.atomic import write_json, write_npz
from nphm_core.core.errors import ScanError
from nphm_core.core.layout import Layout, ScanId
from nphm_core.core.morphable import MorphableModel, load_model_cached
from nphm_core.core.runner import FAILED, ItemRecord
from nphm_core.core.scan_io import load_scan, save_scan
from nphm_core.sources.albedo import paint_albedo
from nphm_core.sources.config import DataParams
from nphm_core.sources.expressions import EXPRESSIONS, expression_parameters
from nphm_core.sources.scanner import SubjectStyle, simulate_scan

logger = logging.getLogger(__name__)

SCAN_SUFFIXES = (".ply", ".obj")


def resolve_path(root: Path, value: str) -> Path:
    """A params path: absolute as given, relative ones from the project root."""
    path = Path(value).expanduser()
    return path if path.is_absolute() else (root / path).resolve()


def build_template_model(data: DataParams, root: Path, seed: int) -> MorphableModel:
    """The model of the source (synthetic or ICT; the synthetic one for folder scans), with albedo."""
    if data.source == "ict":
        from nphm_core.sources.ict import load_ict_model

        model = load_ict_model(resolve_path(root, data.ict_path))
    else:
        from nphm_core.sources.synthetic_head import build_synthetic_head_model

        model = build_synthetic_head_model(seed=seed)
    if model.vertex_colors is None:
        albedo = paint_albedo(model.v_template, model.landmarks(model.v_template), model.vertex_regions, seed)
        model = dataclasses.replace(model, vertex_colors=albedo)
    return model


def reset_ground_truth(layout: Layout, data: DataParams) -> None:
    """Start the truth folder for ``data.source``: a user's folder has none, so any truth
    left by an earlier simulated run is removed (metrics would read it as this data's)."""
    has_truth = data.source != "folder"
    if not has_truth:
        shutil.rmtree(layout.ground_truth_dir(), ignore_errors=True)
    write_json(layout.ground_truth_source(), {"source": data.source, "has_truth": has_truth})


def simulated_scan_ids(data: DataParams) -> list[ScanId]:
    unknown = [name for name in data.expressions if name not in EXPRESSIONS]
    if unknown:
        raise ValueError(f"params: data.expressions: unknown {unknown}; known: {', '.join(EXPRESSIONS)}")
    return [ScanId(f"{subject:03d}", name) for subject in range(data.subjects) for name in data.expressions]


def folder_scan_ids(root: Path) -> tuple[list[ScanId], list[ItemRecord]]:
    """Every ``<subject>/<expression>`` folder under ``root``, and failure records for
    subjects that have no expression folder at all.

    An expression folder without a scan file is listed: its failure is reported with the
    other scans' when it is acquired.
    """
    if not root.is_dir():
        raise FileNotFoundError(f"data.root: {root} is not a folder")
    scans, empty = [], []
    for subject in sorted(path for path in root.iterdir() if path.is_dir()):
        expressions = sorted(path for path in subject.iterdir() if path.is_dir())
        if not expressions:
            empty.append(ItemRecord(f"{subject.name}/-", FAILED, f"{subject}: no expression folders (expected <subject>/<expression>/scan.ply)"))
        scans += [ScanId(subject.name, expression.name) for expression in expressions]
    return scans, empty


@dataclasses.dataclass(frozen=True)
class SimulatedAcquisition:
    """Picklable per-scan work for the simulated sources."""

    layout: Layout
    data: DataParams
    seed: int

    def __call__(self, scan_id: ScanId) -> dict:
        model = load_model_cached(self.layout.template_model())
        subject = int(scan_id.subject)
        subject_rng = np.random.default_rng([self.seed, subject])
        shape = subject_rng.normal(0.0, self.data.scanner.identity_std, model.num_shape)
        style = SubjectStyle.random(subject_rng)
        expression_rng = np.random.default_rng([self.seed, subject, self.data.expressions.index(scan_id.expression)])
        expression, pose = expression_parameters(model, scan_id.expression, expression_rng.uniform(0.8, 1.1))
        scan, truth = simulate_scan(model, model.vertex_colors, shape, expression, pose, style, self.data.scanner, expression_rng)
        save_scan(self.layout.scan_mesh(scan_id), scan)
        write_npz(self.layout.ground_truth(scan_id), **truth.arrays())
        return {"vertices": len(scan.vertices), "faces": len(scan.faces)}


@dataclasses.dataclass(frozen=True)
class FolderAcquisition:
    """Picklable per-scan work for a user's folder of scans."""

    layout: Layout
    scans_root: Path

    def __call__(self, scan_id: ScanId) -> dict:
        folder = self.scans_root / scan_id.subject / scan_id.expression
        candidates = [folder / f"scan{suffix}" for suffix in SCAN_SUFFIXES]
        found = [path for path in candidates if path.exists()]
        if not found:
            raise ScanError(f"{folder}: no scan.ply or scan.obj in this expression folder")
        scan = load_scan(found[0])
        save_scan(self.layout.scan_mesh(scan_id), scan)
        return {"vertices": len(scan.vertices), "faces": len(scan.faces), "source_file": str(found[0])}
