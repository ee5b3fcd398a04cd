"""The paper's Table 4 (identity ablations over K and symmetry) from DVC experiments.

``make ablations`` runs each variant as a DVC experiment; this module reads what
``dvc exp show --json`` reports (the params and the revision of every experiment and of
the workspace), each one's ``metrics/evaluate.json`` (a plain output, not a DVC metric:
read from the revision) and writes ``reports/ablations.md``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from nphm_core.evaluation.uncertainty import interval_cell
from nphm_core.pipeline.atomic import write_bytes
from nphm_core.pipeline.layout import Layout

PAPER_TABLE4 = {(1, False): 0.254, (12, True): 0.289, (26, True): 0.237, (39, False): 0.230, (39, True): 0.206}
"""Paper Table 4, identity L1-Chamfer (x 1e-2 as printed), keyed by (K, symmetric)."""


@dataclasses.dataclass(frozen=True)
class AblationRun:
    name: str
    anchors: int
    symmetric: bool
    face: dict[str, float | None]
    head: dict[str, float | None]


def _runs(node: Any):
    """Every dict in ``dvc exp show --json`` output that carries params."""
    if isinstance(node, dict):
        data = node.get("data")
        if isinstance(data, dict) and "params" in data:
            yield node
        for value in node.values():
            yield from _runs(value)
    elif isinstance(node, list):
        for value in node:
            yield from _runs(value)


def ablation_runs(exp_show: list, evaluation_at: Callable[[str], dict | None]) -> list[AblationRun]:
    """The workspace and every experiment with an NPHM identity evaluation, deduplicated by
    name; ``evaluation_at(rev)``: ``metrics/evaluate.json`` at a revision of ``exp_show``
    (``"workspace"`` for the work tree), None where it has none."""
    runs: dict[str, AblationRun] = {}
    for node in _runs(exp_show):
        data = node["data"]
        rev = data.get("rev") or node.get("rev")
        try:
            identity = data["params"]["params.yaml"]["data"]["nphm"]["identity"]
            evaluation = evaluation_at(rev) if rev else None
            face, head = evaluation["identity"]["nphm"], evaluation["head"]["identity"]["nphm"]
        except (KeyError, TypeError):
            continue
        name = node.get("name") or rev or "?"
        runs.setdefault(name, AblationRun(name, int(identity["anchors"]), bool(identity["symmetric"]), face, head))
    return sorted(runs.values(), key=lambda run: (run.anchors, run.symmetric, run.name))


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def ablation_report(runs: list[AblationRun]) -> str:
    lines = [
        "# Identity ablations (paper Table 4)",
        "",
        "NPHM identity fitted to a single depth map of each held-out neutral scan, per DVC experiment "
        "(`make ablations`; K = 1 is the global member alone, i.e. NPM). Written by `python -m tools.ablation_report`.",
        "",
        "| run | K | symmetry | face L1-Chamfer (mm) | its 95 % interval | face N.C. | face F@1.5mm | head L1-Chamfer (mm) | paper L1-Chamfer (x1e-2) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        paper = PAPER_TABLE4.get((run.anchors, run.symmetric))
        lines.append(
            f"| {run.name} | {run.anchors} | {'yes' if run.symmetric else 'no'} | {_cell(run.face.get('chamfer_l1_mm'))} | "
            f"{interval_cell(run.face.get('chamfer_l1_mm_ci95'))} | "
            f"{_cell(run.face.get('normal_consistency'))} | {_cell(run.face.get('fscore_1.5mm'))} | {_cell(run.head.get('chamfer_l1_mm'))} | "
            f"{'-' if paper is None else f'{paper:.3f}'} |"
        )
    if not runs:
        lines.append("| (no experiment with an evaluation yet: run `make ablations`) | | | | | | | | |")
    return "\n".join(lines) + "\n"


def write_ablation_report(layout: Layout, exp_show: list, evaluation_at: Callable[[str], dict | None]) -> list[AblationRun]:
    runs = ablation_runs(exp_show, evaluation_at)
    write_bytes(layout.report_dir() / "ablations.md", ablation_report(runs).encode())
    return runs


def named_runs(shown: list) -> list:
    """Hide the results of unnamed commits (the same workspace run seen at each commit);
    their experiments and the workspace stay."""
    return [entry if entry.get("name") or entry.get("rev") == "workspace" else {**entry, "data": {}} for entry in shown]
