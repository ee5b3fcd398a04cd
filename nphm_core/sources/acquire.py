"""The ``acquire`` stage's work: bring scans into ``data/acquire`` from one of three sources.

- ``synthetic``: the procedural head model (built by this project) through the scanner.
- ``ict``: ICT-FaceKit Light through the same scanner.
- ``folder``: a user's scans, ``<root>/<subject>/<expression>/scan.ply|obj``, less what
  no scanner of the head gives (:func:`clean_scan`).

Every source writes the same artifacts: ``scan.ply`` per scan (scanner frame and units,
vertex colours) and one FLAME-format template model whose mean face defines the
canonical frame. Simulated sources also write ground truth, apart from the scans.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from pathlib import Path

import numpy as np

from nphm_core.pipeline.atomic import write_json, write_npz
from nphm_core.pipeline.errors import ParamsError, ScanError, one_line
from nphm_core.pipeline.layout import Layout, ScanId, safe_name
from nphm_core.pipeline.runner import FAILED, ItemRecord, fingerprint
from nphm_core.scans.morphable import MorphableModel, load_model_cached
from nphm_core.scans.scan_cleanup import clean_scan
from nphm_core.scans.scan_io import load_scan, save_scan
from nphm_core.sources.albedo import paint_albedo
from nphm_core.sources.config import DataParams, resolve_path
from nphm_core.sources.expressions import EXPRESSIONS, expression_parameters
from nphm_core.sources.folder_manifest import FolderManifest, file_sha256, list_folder
from nphm_core.sources.scanner import SubjectStyle, simulate_scan

logger = logging.getLogger(__name__)

SCAN_SUFFIXES = (".ply", ".obj")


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


def write_template_model(layout: Layout, data: DataParams, seed: int, computation: str) -> None:
    """The source's template model (:func:`build_template_model`) at
    ``layout.template_model()``, built only when the one there was not built from the same
    model source, seed and code (``computation``): building the synthetic head takes ~10 s,
    and every run of ``acquire`` needs the model. Its record,
    ``layout.template_record()``, holds that key and the file's hash, so a model file
    replaced or damaged since is built again."""
    path, record = layout.template_model(), layout.template_record()
    key = fingerprint(_model_source(layout.root, data), seed, computation)
    try:
        kept = json.loads(record.read_text())
        if kept == {"fingerprint": key, "sha256": file_sha256(path)}:
            return
    except (OSError, ValueError):
        pass  # no model yet, or no readable record: build it
    build_template_model(data, layout.root, seed).save(path)
    write_json(record, {"fingerprint": key, "sha256": file_sha256(path)})


def _model_source(root: Path, data: DataParams) -> list[str]:
    """What the template model is built from: the ICT kit's content, or the synthetic head
    (the model of the synthetic and folder sources alike)."""
    if data.source != "ict":
        return ["synthetic"]
    kit = resolve_path(root, data.ict_path)
    files = sorted(p for p in kit.rglob("*") if p.is_file()) if kit.is_dir() else [kit]
    return ["ict", *(f"{p.relative_to(kit) if kit.is_dir() else p.name}:{file_sha256(p)}" for p in files)]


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
        raise ParamsError(f"params: data.expressions: unknown {unknown}; known: {', '.join(EXPRESSIONS)}")
    return [ScanId(f"{subject:03d}", name) for subject in range(data.subjects) for name in data.expressions]


def folder_scan_ids(
    root: Path, manifest: FolderManifest | None = None
) -> tuple[dict[ScanId, str], list[ItemRecord], dict[str, str]]:
    """Every ``<subject>/<expression>`` folder in the listing of ``root`` (its
    :class:`FolderManifest`; None lists it now, hashing every file), failure records for
    the entries that cannot be acquired, and the folder of each scan id.

    A folder name the layout cannot hold (spaces, accents, ...) gets a safe id
    (:func:`~nphm_core.pipeline.layout.safe_name`; ``Zoë Smith/neutral open`` ->
    ``Zoe_Smith/neutral_open``) and keeps its name in the map; a name with no safe id, or
    one whose safe id another folder already has, fails with the reason. Subject and
    expression folders may be links inside ``root`` (the map holds where they lead); a
    second name for a scan already listed (a linked folder, or a scan file linked to
    another's) fails naming both, so no scan is acquired twice; so do a subject linking to
    ``root`` itself and an entry the listing refused (a link out of ``root``, a FIFO, ...).
    An expression folder without a scan file is listed: its failure is reported with the
    other scans' when it is acquired. Failure ids are unique (``_2``, ``_3`` appended to
    the last part where two entries map to one id) and reasons one line.

    Returns:
        items: scan id -> a hash of its folder's files and of the files directly in its
            subject folder (:meth:`FolderManifest.scan_content`; a subject's scans may
            share a texture there), so a scan or its texture replaced under the same name
            is acquired again.
        failed: records of the entries that cannot be acquired.
        folders: ``str(scan id)`` -> the folder's real path relative to ``root`` (links
            followed).
    """
    if not root.is_dir():
        raise ParamsError(f"params: data.root: {root} is not a folder (expected <subject>/<expression>/scan.ply under it)")
    manifest = manifest or list_folder(root, {})[0]
    items, folders, listed_as = {}, {}, {}
    failures: list[tuple[str, str]] = []

    def fail(item: str, reason: str) -> None:
        failures.append((item, one_line(reason)))

    for path, why in manifest.refused.items():
        if path.count("/") <= 1:  # where a subject or an expression folder would be
            subject, _, expression = path.partition("/")
            fail(f"{safe_name(subject) or 'unnamed'}/{safe_name(expression) or '-'}", f"{root / path}: refused, {why}")
    listed: list[tuple[ScanId, str]] = []
    for subject in (path for path in manifest.folders if "/" not in path):
        subject_id = safe_name(subject)
        if manifest.resolve(subject) == "":
            fail(f"{subject_id or 'unnamed'}/-", f"{root / subject}: a link to data.root itself; refused")
            continue
        expressions = manifest.subfolders(subject)
        if not expressions:
            fail(f"{subject_id or 'unnamed'}/-", f"{root / subject}: no expression folders (expected <subject>/<expression>/scan.ply)")
        for expression in expressions:
            relative = f"{subject}/{expression}"
            expression_id = safe_name(expression)
            if not subject_id or not expression_id:
                fail(f"{subject_id or 'unnamed'}/{expression_id or 'unnamed'}", f"{root / relative}: no usable id in this folder name; rename it with letters or digits")
                continue
            listed.append((ScanId(subject_id, expression_id), relative))
    # A scan reached through no link is acquired under its own name before any link to it.
    claimed: dict[str, str] = {}  # real scan file (or folder) -> the listed folder acquired from it
    for scan_id, relative in sorted(listed, key=lambda entry: (manifest.resolve(entry[1]) != entry[1], entry[1])):
        real = manifest.resolve(relative)
        scan_file = next((manifest.resolve(f"{real}/scan{suffix}") for suffix in SCAN_SUFFIXES if manifest.has_file(f"{real}/scan{suffix}")), real)
        if str(scan_id) in folders:
            fail(f"{scan_id}", f"{root / relative}: its id {scan_id} is already {root / listed_as[str(scan_id)]}'s; rename one of them")
        elif scan_file in claimed:
            fail(f"{scan_id}", f"{root / relative}: its scan is {root / scan_file}, which is acquired as {root / claimed[scan_file]}; remove one of them")
        else:
            claimed[scan_file] = relative
            items[scan_id] = manifest.scan_content(real)
            folders[str(scan_id)] = real
            listed_as[str(scan_id)] = relative
    return items, _unique_failures(failures, set(folders)), folders


def _unique_failures(failures: list[tuple[str, str]], taken: set[str]) -> list[ItemRecord]:
    """Failure records of ``(item, reason)`` pairs, an item id that a scan or an earlier
    failure has already taken given ``_2``, ``_3``, ... on its last part."""
    records = []
    for item, reason in failures:
        subject, _, expression = item.partition("/")
        unique, copy = item, 1
        while unique in taken:
            copy += 1
            unique = f"{subject}/{expression}_{copy}" if expression != "-" else f"{subject}_{copy}/-"
        taken.add(unique)
        records.append(ItemRecord(unique, FAILED, reason))
    return records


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
    folders: dict[str, str]  # str(scan id) -> its folder under scans_root (names kept as they are)
    interior: str  # DataParams.interior: drop or keep
    clutter: str  # DataParams.clutter: drop or keep
    refused: dict[str, str] = dataclasses.field(default_factory=dict)  # FolderManifest.refused: never to open, and why

    def __call__(self, scan_id: ScanId) -> dict:
        relative = self.folders[str(scan_id)]
        folder = self.scans_root / relative
        names = [f"scan{suffix}" for suffix in SCAN_SUFFIXES]
        for name in names:
            if f"{relative}/{name}" in self.refused:
                raise ScanError(f"{folder / name}: refused, {self.refused[f'{relative}/{name}']}")
        found = [folder / name for name in names if (folder / name).exists()]
        if not found:
            raise ScanError(f"{folder}: no scan.ply or scan.obj in this expression folder")
        if len(found) > 1:
            logger.warning("%s: both %s; acquiring %s", folder, " and ".join(path.name for path in found), found[0].name)
        scan, dropped = clean_scan(load_scan(found[0], asset_root=self.scans_root), self.interior, self.clutter, found[0])
        save_scan(self.layout.scan_mesh(scan_id), scan)
        return {
            "vertices": len(scan.vertices),
            "faces": len(scan.faces),
            **dropped,
            "source_file": str(found[0].relative_to(self.scans_root)),  # under data.root: the same in every clone
        }
