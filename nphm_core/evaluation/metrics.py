"""``metrics/evaluate.json``: the paper's figures per task and method over the held-out scans."""

from __future__ import annotations

import numpy as np

from nphm_core.evaluation.uncertainty import mean_interval
from nphm_core.pipeline.layout import ScanId
from nphm_core.pipeline.runner import StageReport

EVALUATION_KEYS = ("chamfer_l1_mm", "normal_consistency", "fscore_1.5mm", "fscore_1mm", "fscore_5mm", "seconds_per_fit")


def evaluation_rows(report: StageReport) -> dict[str, dict[str, list[dict]]]:
    """{"identity" | "expression": {method: [per-scan result dicts]}} from the evaluate
    report (a subject's canonical scan is its identity task); failed fits are kept (they
    carry ``error``)."""
    rows: dict[str, dict[str, list[dict]]] = {"identity": {}, "expression": {}}
    for record in report.records:
        if not record.ok:
            continue
        for scan, by_method in record.values["scans"].items():
            task = "identity" if ScanId.parse(scan).expression == record.values["canonical_expression"] else "expression"
            for method, result in by_method.items():
                rows[task].setdefault(method, []).append({"scan": scan, **result})
    return rows


def scan_values(rows: dict[str, dict[str, list[dict]]], task: str, method: str, region: str, key: str) -> dict[str, float]:
    """{scan name: ``key`` of ``region``} over the scans ``method`` fitted in ``task``."""
    return {row["scan"]: row[region][key] for row in rows[task].get(method, []) if "error" not in row}


def evaluate_metrics(report: StageReport, methods: list[str], seed: int) -> dict:
    """``metrics/evaluate.json``: per task and method, the mean over held-out scans of the
    face-region figures, with ``chamfer_l1_mm_ci95``, the 95 % interval of that mean by a
    bootstrap over people (:mod:`~nphm_core.evaluation.uncertainty`, drawn from ``seed``),
    and under ``head`` the same for the whole head; a method with no successful fit in a
    task has None values."""
    rows = evaluation_rows(report)

    def mean(task: str, method: str, region: str) -> dict:
        fitted = [row for row in rows[task].get(method, []) if "error" not in row]
        values = {}
        for key in EVALUATION_KEYS:
            numbers = [row["seconds_per_fit"] if key == "seconds_per_fit" else row[region][key] for row in fitted]
            values[key] = float(np.mean(numbers)) if numbers else None
        interval = mean_interval(scan_values(rows, task, method, region, "chamfer_l1_mm"), seed)
        values["chamfer_l1_mm_ci95"] = None if interval is None else [interval.low, interval.high]
        return values

    out = {task: {method: mean(task, method, "face") for method in methods} for task in ("identity", "expression")}
    out["head"] = {
        task: {method: mean(task, method, "head") for method in methods} for task in ("identity", "expression")
    }
    return out


def headline_figures(metrics: dict, method: str) -> dict[str, float | None]:
    """The face and whole-head L1-Chamfer (mm) of ``method`` in both tasks, from
    :func:`evaluate_metrics`; None where it was not fitted."""
    return {
        f"{task}_{region}_mm": (figures[task].get(method) or {}).get("chamfer_l1_mm")
        for region, figures in (("face", metrics), ("head", metrics["head"]))
        for task in ("identity", "expression")
    }
