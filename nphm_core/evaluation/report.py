"""``reports/evaluation.md`` and its figure: the paper's Tables 2 and 3 measured on the
held-out subjects, the paper's own numbers alongside, fitting times, failures, and a
picture of input points, every method's reconstruction and the scan side by side."""

from __future__ import annotations

import logging

import numpy as np

from nphm_core.evaluation.metrics import evaluation_rows, scan_values
from nphm_core.evaluation.uncertainty import DRAWS, LEVEL, Interval, difference_interval, interval_cell, person_of
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT
from nphm_core.models.config import identity_model_name
from nphm_core.pipeline.atomic import write_bytes
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.provenance import provenance_lines
from nphm_core.pipeline.runner import StageReport
from nphm_core.scans.canonical import load_canonical_scan
from nphm_core.scans.previews import grid, render_mesh, save_png, splat_points
from nphm_core.scans.render import RenderParams, frontal_camera
from nphm_core.scans.scan_io import load_scan

logger = logging.getLogger(__name__)

ORDER = ("flame", "global_pca", "local_pca", "imface", "npm", "nphm")
NAMES = {
    "flame": "FLAME-format model",
    "global_pca": "Global PCA",
    "local_pca": "Local PCA",
    "imface": "ImFace-style (backward)",
    "npm": "NPM",
    "nphm": "NPHM",
}
PAPER_IDENTITY = {
    "flame": (0.640, 0.931, 0.530),
    "global_pca": (0.563, 0.954, 0.571),
    "local_pca": (0.416, 0.960, 0.756),
    "imface": (0.312, 0.971, 0.883),
    "npm": (0.200, 0.975, 0.947),
    "nphm": (0.182, 0.978, 0.954),
}
"""Paper Table 2 (L1-Chamfer x 1e-2 as printed, N.C., F@1.5 mm); ``imface`` is its ImFace*
row (ImFace retrained on the paper's data)."""
PAPER_EXPRESSION = {"imface": (0.321, 0.971, 0.879), "npm": (0.299, 0.962, 0.891), "nphm": (0.272, 0.969, 0.913)}
"""Paper Table 3."""
ORDERING = ("nphm", "npm", "imface", "local_pca", "global_pca")
"""The paper's ranking on L1-Chamfer, best first."""


def _cell(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _paper_cell(values: tuple[float, float, float]) -> str:
    """The paper's Chamfer as printed (1e-2 of its frame) and in mm, then N.C. and F@1.5."""
    chamfer, normals, fscore = values
    return f"{chamfer:.3f} ({chamfer * 1e-2 * MM_PER_CANONICAL_UNIT:.2f} mm) / {normals:.3f} / {fscore:.3f}"


def _table(metrics: dict, paper: dict, methods: list[str]) -> list[str]:
    lines = [
        "| method | L1-Chamfer (mm) | its 95 % interval | N.C. | F@1mm | F@1.5mm | F@5mm | paper: L1-Chamfer x1e-2 (mm) / N.C. / F@1.5 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for method in [m for m in ORDER if m in methods]:
        row = metrics.get(method, {})
        quoted = _paper_cell(paper[method]) if method in paper else "-"
        lines.append(
            f"| {NAMES[method]} | {_cell(row.get('chamfer_l1_mm'), 3)} | {interval_cell(row.get('chamfer_l1_mm_ci95'))} | "
            f"{_cell(row.get('normal_consistency'), 3)} | "
            f"{_cell(row.get('fscore_1mm'), 3)} | {_cell(row.get('fscore_1.5mm'), 3)} | {_cell(row.get('fscore_5mm'), 3)} | {quoted} |"
        )
    return lines


def _significance(holds: bool, difference: Interval | None) -> str:
    if difference is None:
        return "no scan both fitted"
    bounds = f"difference {difference.low:+.3f} to {difference.high:+.3f} mm"
    if not difference.excludes_zero():
        return f"{bounds}: not significant at {LEVEL:.0%}"
    return f"{bounds}: significant at {LEVEL:.0%}" if holds else f"{bounds}: significantly the other way"


def ordering_verdict(metrics: dict, rows: dict[str, dict[str, list[dict]]], seed: int) -> list[str]:
    """Which of the paper's pairwise orderings (NPHM < NPM < ImFace < Local PCA < Global PCA on
    L1-Chamfer) hold on the face-region figures of each task, and whether each is significant:
    the 95 % interval of the difference of the two means (paired bootstrap over people,
    :func:`~nphm_core.evaluation.uncertainty.difference_interval`) excludes zero."""
    lines = []
    for task in ("identity", "expression"):
        chamfer = {m: metrics[task].get(m, {}).get("chamfer_l1_mm") for m in ORDERING}
        for better, worse in zip(ORDERING, ORDERING[1:]):
            a, b = chamfer[better], chamfer[worse]
            if a is None or b is None:
                verdict = "not measured (a method has no successful fit)"
            elif task == "identity" and identity_model_name(better) == identity_model_name(worse):
                verdict = (
                    f"the same identity network and fit, by construction ({a:.3f} vs {b:.3f} mm: "
                    "the metric's surface samples differ per method)"
                )
            else:
                difference = difference_interval(
                    scan_values(rows, task, better, "face", "chamfer_l1_mm"),
                    scan_values(rows, task, worse, "face", "chamfer_l1_mm"),
                    seed,
                )
                verdict = ("holds" if a < b else "does NOT hold") + f" ({a:.3f} vs {b:.3f} mm; {_significance(a < b, difference)})"
            lines.append(f"- {task}: {NAMES[better]} better than {NAMES[worse]}: {verdict}")
    return lines


def interval_note(rows: dict[str, dict[str, list[dict]]]) -> str:
    """What the intervals are, with the number of people they resample."""
    people = sorted({person_of(row["scan"]) for task in rows.values() for results in task.values() for row in results})
    return (
        f"Intervals: {LEVEL:.0%} bootstrap intervals of the mean over held-out scans, resampling the "
        f"{len(people)} held-out people (each with all their scans) with replacement, {DRAWS} draws; "
        "an ordering is significant when the interval of the paired difference excludes zero."
        + (
            " With this few people an interval is little more than the range of the people's own "
            "means, and 'significant' says that every held-out person agrees, not that more people would."
            if len(people) < 5
            else ""
        )
    )


def direction_lines(metrics: dict) -> list[str]:
    """Forward (NPM) against backward (ImFace-style) deformation, the same identity network
    under both, measured on the expression scans; empty unless both were fitted."""
    lines = []
    for region, figures in (("face", metrics["expression"]), ("head", metrics["head"]["expression"])):
        forward, backward = (figures.get(m, {}).get("chamfer_l1_mm") for m in ("npm", "imface"))
        if forward is None or backward is None:
            continue
        lines.append(
            f"- {region}: forward (NPM) {forward:.3f} mm, backward (ImFace-style) {backward:.3f} mm L1-Chamfer "
            f"({'forward' if forward < backward else 'backward'} better by {abs(forward - backward):.3f} mm)"
        )
    if lines:
        lines = [
            "## Forward against backward deformation",
            "",
            "The ImFace-style model deforms observed points backward into NPM's identity network "
            "(no root finding); NPM deforms canonical points forward. Same identity network and fitted "
            "identity code, same data and fit budget; the backward model is also trained on the posed "
            "scans' surfaces (|SDF| there), which the forward models are not. Expression scans:",
            "",
            *lines,
            "",
        ]
    return lines


def write_figure(layout: Layout, report: StageReport, methods: list[str], rows: int = 4) -> None:
    """One row per held-out scan (neutral and one expression per subject, up to ``rows``):
    input points, each method's reconstruction, the scan."""
    shown: list[ScanId] = []
    for record in report.records:
        if record.ok:
            scans = sorted(ScanId.parse(s) for s in record.values["scans"])
            canonical = record.values["canonical_expression"]
            shown += [s for s in scans if s.expression == canonical][:1] + [s for s in scans if s.expression != canonical][:1]
    images = []
    for scan_id in shown[:rows]:
        scan = load_canonical_scan(layout, scan_id)
        camera = frontal_camera(scan.vertices, RenderParams(width=256, height=256))
        row = [
            splat_points(np.load(layout.evaluation_input(scan_id))["points"], camera)
            if layout.evaluation_input(scan_id).exists()
            else np.zeros((256, 256, 3), np.uint8)
        ]
        for method in [m for m in ORDER if m in methods]:
            path = layout.evaluation_mesh(scan_id, method)
            mesh = load_scan(path) if path.exists() else None
            row.append(
                render_mesh(mesh.vertices, mesh.faces, camera=camera)
                if mesh is not None
                else np.zeros((256, 256, 3), np.uint8)
            )
        row.append(render_mesh(scan.vertices, scan.faces, camera=camera))
        images += row
    if images:
        labels = ["input points", *(NAMES[m] for m in ORDER if m in methods), "scan"]
        figure = grid(images, len(labels), column_labels=labels, row_labels=[str(s) for s in shown[:rows]])
        save_png(layout.evaluation_figure(), figure)


def write_report(
    layout: Layout,
    metrics: dict,
    report: StageReport,
    methods: list[str],
    held_out: list[str],
    linear_regularisation: dict[str, float],
    origin: dict,
    seed: int,
) -> None:
    """``reports/evaluation.md`` and its figure; ``linear_regularisation``: the PCA fits'
    ridge weight per model, as chosen by ``tune_pca``; ``origin``: the run's
    :func:`~nphm_core.pipeline.provenance.provenance`; ``seed``: the bootstrap's. Wall times stay in the metrics, so that a
    rerun on the same machine writes the same report."""
    rows = evaluation_rows(report)
    failures = [
        (task, method, row["scan"], row["error"])
        for task, by_method in rows.items()
        for method, results in by_method.items()
        for row in results
        if "error" in row
    ]
    skipped = [(record.item, record.reason) for record in report.records if not record.ok]
    counts = {task: {m: sum("error" not in r for r in rows[task].get(m, [])) for m in methods} for task in rows}
    lines = [
        "# Evaluation: fitting to a single frontal depth map of unseen people",
        "",
        f"Held-out subjects: {', '.join(held_out) or 'none'} (never seen by a training stage). "
        "Each method sees only the points of one frontal depth map of each scan (the mesh "
        "baselines also its 68 landmarks); metrics are against the whole scan, in the face "
        "region (tables below) and the head above the torso cut. Written by `python -m stages.evaluate`.",
        "",
        "Ridge weight of the PCA fits, chosen by `tune_pca` on validation subjects (the last "
        "training subjects, left out of a PCA refit), never on the held-out ones: "
        + (
            ", ".join(f"{NAMES[name]} {weight:g}" for name, weight in sorted(linear_regularisation.items()))
            or "none chosen"
        )
        + " (mm^2 per squared coefficient).",
        "",
        interval_note(rows),
        "",
        "## Identity (neutral scans; paper Table 2)",
        "",
        *_table(metrics["identity"], PAPER_IDENTITY, methods),
        "",
        "## Expression (other scans, identity fixed for the neural models; paper Table 3)",
        "",
        *_table(metrics["expression"], PAPER_EXPRESSION, methods),
        "",
        "## Whole head (above the torso cut)",
        "",
        "Identity:",
        "",
        *_table(metrics["head"]["identity"], {}, methods),
        "",
        "Expression:",
        "",
        *_table(metrics["head"]["expression"], {}, methods),
        "",
        "## The paper's ordering, measured here (face region, L1-Chamfer)",
        "",
        *ordering_verdict(metrics, rows, seed),
        "",
        *direction_lines(metrics),
        "The paper's numbers come from 87 training identities at full network size; compare "
        "the ordering, not the values (the paper prints Chamfer in units of 1e-2 of its frame).",
        "",
        "Identity ablations over K and symmetry (paper Table 4): `make ablations` writes `ablations.md`.",
        "",
        "## Fits",
        "",
        "Fitting times per scan are `seconds_per_fit` in `metrics/evaluate.json`.",
        "",
        "| method | fits (identity / expression) |",
        "|---|---|",
        *[f"| {NAMES[m]} | {counts['identity'][m]} / {counts['expression'][m]} |" for m in ORDER if m in methods],
        "",
        "## Failures",
        "",
        *(
            [f"- {task} {scan} {NAMES.get(method, method)}: {error}" for task, method, scan, error in failures]
            or ["- none"]
        ),
        *[f"- subject {item}: {reason}" for item, reason in skipped],
        "",
        f"![input points, {', '.join(NAMES[m] for m in ORDER if m in methods)}, scan](evaluation.png)",
        "",
        *provenance_lines(origin),
        "",
    ]
    write_bytes(layout.evaluation_report(), "\n".join(lines).encode())
    write_figure(layout, report, methods)
