"""What every stage produced for one scan: artifacts, key numbers, failures, previews."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from nphm_core.pipeline.layout import STAGES, Layout, ScanId, SubjectId
from nphm_core.pipeline.runner import read_record
from nphm_core.scans.previews import grid, save_png

SHEET_TILE = 320
SHEET_COLUMNS = 3
"""Previews per row of a contact sheet (one long strip was 3000 px wide)."""


@dataclasses.dataclass
class StageSummary:
    stage: str
    status: str  # ok / failed / skipped / not run
    reason: str
    values: dict
    artifacts: list[tuple[Path, int]]  # (path, bytes)
    preview: Path | None


def summarise(layout: Layout, scan: ScanId) -> list[StageSummary]:
    """Each stage's summary for ``scan``; a stage that maps over subjects (``flame_fit``)
    has no record of the scan's own, and shows its subject's."""
    summaries = []
    for stage in STAGES:
        record = read_record(layout, layout.record(stage, scan)) or read_record(layout, layout.subject_record(stage, SubjectId(scan.subject)))
        folder = layout.scan_dir(stage, scan)
        artifacts = sorted((path, path.stat().st_size) for path in folder.glob("*") if path.is_file() and path.name != "record.json") if folder.is_dir() else []
        preview = layout.preview(stage, scan)
        summaries.append(
            StageSummary(
                stage,
                record.status if record else "not run",
                record.reason if record else "",
                record.values if record else {},
                artifacts,
                preview if preview.exists() else None,
            )
        )
    return summaries


def format_summary(scan: ScanId, summaries: list[StageSummary], root: Path) -> str:
    lines = [f"scan {scan}"]
    for summary in summaries:
        lines.append(f"  {summary.stage}: {summary.status}" + (f" - {summary.reason}" if summary.reason else ""))
        for key, value in summary.values.items():
            lines.append(f"      {key}: {_short(value)}")
        for path, size in summary.artifacts:
            lines.append(f"      {path.relative_to(root)}  ({size / 1024:.1f} KiB)")
    return "\n".join(lines)


def _short(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def contact_sheet(summaries: list[StageSummary]) -> np.ndarray | None:
    """The stage previews in rows of :data:`SHEET_COLUMNS`, each scaled to a common height,
    centred on a common width and labelled with its stage."""
    tiles = []
    for summary in summaries:
        if summary.preview is None:
            continue
        image = cv2.cvtColor(cv2.imread(str(summary.preview)), cv2.COLOR_BGR2RGB)
        scale = SHEET_TILE / image.shape[0]
        image = cv2.resize(image, (max(1, int(image.shape[1] * scale)), SHEET_TILE), interpolation=cv2.INTER_AREA)
        cv2.putText(image, summary.stage, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
        tiles.append(image)
    if not tiles:
        return None
    width = max(tile.shape[1] for tile in tiles)
    padded = []
    for tile in tiles:
        left = (width - tile.shape[1]) // 2
        padded.append(np.pad(tile, ((0, 0), (left, width - tile.shape[1] - left), (0, 0))))
    return grid(padded, min(SHEET_COLUMNS, len(padded)))


def write_contact_sheet(layout: Layout, scan: ScanId, summaries: list[StageSummary]) -> Path | None:
    sheet = contact_sheet(summaries)
    if sheet is None:
        return None
    path = layout.contact_sheet(scan)
    save_png(path, sheet)
    return path
