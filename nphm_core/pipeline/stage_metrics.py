"""What every stage's metrics share; the only reader of the simulated scanner's ground truth.

Every stage writes ``metrics/<stage>.json`` with a fixed set of keys. Accuracy keys are
``null`` when there is no ground truth (a user's own scans).
"""

from __future__ import annotations

import numpy as np

from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.runner import FAILED, SKIPPED, StageReport

TRUTH_UNITS_MM = 1.0
"""The simulated scanner writes scans and truth in millimetres."""


def read_truth(layout: Layout, scan_id: ScanId) -> dict[str, np.ndarray] | None:
    """The simulated scanner's truth of one scan (None for a source without truth)."""
    path = layout.ground_truth(scan_id)
    if not path.exists():
        return None
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def percentile(values: list[float], q: float) -> float | None:
    """The q-th percentile of ``values``; None when there are none."""
    return float(np.percentile(values, q)) if values else None


def ok_scans(report: StageReport) -> list[ScanId]:
    return [ScanId.parse(item) for item in report.ok_items]


def basic_metrics(report: StageReport) -> dict:
    """How many scans the stage saw, how many it failed or skipped (an upstream stage failed them)."""
    summary = report.summary()
    return {"scans": len(report.records), "failed": summary[FAILED], "skipped": summary[SKIPPED], "seconds_per_scan": report.seconds_per_item()}
