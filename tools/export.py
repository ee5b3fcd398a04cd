"""Export the registrations in the NPHM release's layout, and the template model as FLAME
files, for the reference tooling and other people's code:

    python -m tools.export <out> [--numbered]

writes ``<out>/<subject>/<expression>/{scan.ply, flame.ply, registration.ply, s.npy, R.npy,
t.npy}`` (meshes in NPHM space, ``x_nphm = s * x_raw @ R.T + t``), ``<out>/ids.json`` and
``<out>/flame/{FLAME_NEUTRAL.pkl, flame_static_embedding.pkl}`` (``smplx.FLAME(model_path=
<out>/flame, num_expression_coeffs=<the model's>, use_face_contour=False)`` loads them),
and for clients that index registrations (the reference's ``DataManager``) this topology's
``landmark_indices.npy``, ``landmark_embedding.npz``, ``anchor_indices.npy`` (once the
identity model is trained), ``neutrals.json`` and a ``README.md`` saying how to use them.
A tool, not a DVC stage: it copies what ``arap_refine`` made.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from nphm_core.models.anchors import AnchorLayout
from nphm_core.models.config import SampleSdfParams
from nphm_core.models.sample_sdf import canonical_expressions
from nphm_core.pipeline.errors import ParamsError, WriteError
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.pipeline.params import load_params_file, parse_section
from nphm_core.pipeline.runner import read_report
from nphm_core.registration.export import export_flame, export_indices, export_release
from nphm_core.scans.morphable import template_model


def _neutrals(layout: Layout, params_path: Path) -> dict[str, str]:
    """Subject -> its canonical expression, as ``sample_sdf.canonical_expression`` picks it."""
    value = parse_section(load_params_file(params_path), "sample_sdf", SampleSdfParams).canonical_expression
    registered: dict[str, list[str]] = {}
    for record in read_report(layout, "arap_refine").records:
        if record.ok:
            scan = ScanId.parse(record.item)
            registered.setdefault(scan.subject, []).append(scan.expression)
    chosen, _ = canonical_expressions(layout, value, {SubjectId(s): "" for s in registered}, registered)
    return chosen


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tools.export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path, help="folder to write the tree into")
    parser.add_argument("--numbered", action="store_true", help="name folders 000, 001, ... (the reference code parses numbers)")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root")
    parser.add_argument("--params", type=Path, default=None, help="params file (default: <root>/params.yaml)")
    parser.add_argument("--model", default="nphm", help="identity model whose anchors to write, where trained (default: nphm)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    layout = Layout(args.root.resolve())
    if not read_report(layout, "arap_refine").ok_items:
        print(f"export: no registered scan in {layout.stage_dir('arap_refine')}; run `dvc repro arap_refine` first", file=sys.stderr)
        raise SystemExit(1)
    try:
        exported = export_release(layout, args.out, args.numbered)
        anchors_path = layout.anchor_layout(args.model)
        anchor_ids = AnchorLayout.load(anchors_path).vertex_ids if anchors_path.exists() else None
        export_indices(layout, args.out, exported, _neutrals(layout, args.params or layout.root / "params.yaml"), anchor_ids)
        export_flame(template_model(layout), args.out / "flame")
    except (WriteError, ParamsError, ValueError) as error:
        print(f"export: {error}", file=sys.stderr)
        raise SystemExit(1) from None
    print(f"export: {len(exported)} scans and the FLAME files in {args.out}")


if __name__ == "__main__":
    main()
