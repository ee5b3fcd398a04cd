"""A model folder's card as Markdown (``README.md`` beside ``model.json``): what the model
was trained on, with which networks and code, and how it scored on held-out people.

It is written from ``model.json``'s description (:meth:`HeadModel.save`), so the card and
the folder cannot disagree; a part the description lacks (a model trained without
``evaluate``) is said to be missing rather than left out.
"""

from __future__ import annotations

import yaml

from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT

METHOD_NAMES = {
    "nphm": "NPHM",
    "npm": "NPM",
    "imface": "ImFace-style",
    "flame": "FLAME-format",
    "local_pca": "Local PCA",
    "global_pca": "Global PCA",
}
"""Evaluation method keys -> the names the report's tables use."""


SOURCE_NOTES = {
    "synthetic": "heads this project's generator drew, not scans of real people: expect smooth, generic fits to real scans",
}
"""Data sources whose card says what training on them means for a user's own scans."""


def model_card(description: dict, folder_name: str, load_path: str | None = None) -> str:
    """The Markdown card of a model folder named ``folder_name`` whose ``model.json``
    holds ``description``; its example loads it from ``load_path`` (default: the name)."""
    card = description.get("card") or {}
    identity = description["identity"]["network"]
    lines = [f"# Head model `{folder_name}`", ""]
    lines += [
        f"A Neural Parametric Head Model ({card.get('model', 'nphm')}) in the project's model-folder format "
        f"`{description['format']}`; frame: {description['frame']} (1 unit = {MM_PER_CANONICAL_UNIT:g} mm).",
        "",
        "```python",
        "from nphm_core.api import HeadModel",
        f'model = HeadModel.load("{load_path or folder_name}")',
        "```",
        "",
        "## Data",
        "",
    ]
    data = card.get("data") or {}
    subjects = description["identity"]["subjects"]
    scans = (description.get("expression") or {}).get("scans") or []
    source = data.get("source", "not recorded")
    lines += [
        f"- source: {source}" + (f" ({SOURCE_NOTES[source]})" if source in SOURCE_NOTES else ""),
        f"- {len(subjects)} training people ({', '.join(subjects[:8])}{', ...' if len(subjects) > 8 else ''}), "
        f"{len(scans)} training scans (people x expressions)",
        "",
        "## Networks",
        "",
        f"- identity: {identity['anchors']} anchors, symmetric sharing {'on' if identity['symmetric'] else 'off'}; "
        f"members {identity['layers']} x {identity['hidden']}; codes {identity['global_dim']} global + "
        f"{identity['anchors'] + 1} x {identity['local_dim']} local (one per anchor, one for the global member)",
    ]
    if "expression" in description:
        expression = description["expression"]["network"]
        lines.append(
            f"- expression (forward deformation): {expression['layers']} x {expression['hidden']}, "
            f"code {expression['expression_dim']}"
        )
    else:
        lines.append("- expression: none (identity only)")
    origin = card.get("provenance") or {}
    lines += [
        "",
        "## Code and training",
        "",
        f"- code: commit {card.get('code_version') or 'not recorded'}; created {card.get('created', 'not recorded')}",
        f"- machine: {origin.get('cpu', 'not recorded')}, torch {origin.get('torch', '?')}",
    ]
    for phase in ("identity", "expression"):
        training = card.get(f"{phase}_training") or {}
        if training:
            loss = (training.get("final_loss") or {}).get("total")
            lines.append(
                f"- {phase} training: {training.get('steps')} steps on {training.get('processes', 1)} process(es), "
                f"final loss {loss:.4g}" if loss is not None else f"- {phase} training: {training.get('steps')} steps"
            )
    lines += ["", *evaluation_lines(card.get("evaluation"), _held_out(card.get("params"))), ""]
    lines += ["The full params the stages ran with are in `model.json` (`card.params`)."]
    return "\n".join(lines) + "\n"


def _held_out(params: str | None) -> int | None:
    """``split.held_out`` of the params text the card carries, None where it has none."""
    try:
        value = (yaml.safe_load(params or "") or {}).get("split", {}).get("held_out")
    except (yaml.YAMLError, AttributeError):
        return None
    return value if isinstance(value, int) else None


def evaluation_lines(evaluation: dict | None, held_out: int | None = None) -> list[str]:
    """The card's evaluation section from ``metrics/evaluate.json``'s content: per task,
    each method's face L1-Chamfer with its 95 % interval, face F@1.5mm and whole-head
    Chamfer, mm; ``held_out`` people (when known) are named in its heading."""
    people = f"{held_out} held-out people" if held_out is not None else "held-out people"
    lines = [f"## Evaluation ({people}, one frontal depth map each; 95 % interval of the mean, bootstrap over people)", ""]
    if not evaluation:
        return [*lines, "Not evaluated: the project that trained it had no `metrics/evaluate.json`."]
    for task in ("identity", "expression"):
        face = evaluation.get(task) or {}
        head = (evaluation.get("head") or {}).get(task) or {}
        if not face:
            continue
        lines += [
            f"**{task}**",
            "",
            "| method | face L1-Chamfer (mm) | 95 % interval | face F@1.5mm | whole head L1-Chamfer (mm) |",
            "|---|---|---|---|---|",
        ]
        for method, figures in face.items():
            low, high = figures.get("chamfer_l1_mm_ci95") or (float("nan"), float("nan"))
            whole = (head.get(method) or {}).get("chamfer_l1_mm", float("nan"))
            lines.append(
                f"| {METHOD_NAMES.get(method, method)} | {figures['chamfer_l1_mm']:.3f} | {low:.3f}-{high:.3f} | "
                f"{figures.get('fscore_1.5mm', float('nan')):.3f} | {whole:.3f} |"
            )
        lines.append("")
    return lines
